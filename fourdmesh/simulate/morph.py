"""Static equilibrium of the rod network: Newton on sparse matrices, ramped actuation, branch choice.

The actuation is ramped from the flat print (``lam = 0``) to its full value (``lam = 1``);
each step is solved by Newton's method with the exact Hessian (:mod:`.rods`), a sparse LU
factorisation (scipy SuperLU) and a backtracking line search on the total energy. Where the
Hessian is indefinite (past a buckling point) the step is regularised (a multiple of the
diagonal added) until it descends, so the solver only ever goes downhill.

A shrinkage pattern stays exactly flat while it shrinks in its plane -- the flat state is an
equilibrium by symmetry -- until it buckles. After each ramp step that is still flat, the
linearised buckling problem ``(K_g) v = eta K_0 v`` of the out-of-plane DOFs is solved
(``K_0`` the bending stiffness of the unloaded flat net, ``K_g`` what the in-plane stresses
add): ``1 + eta < 0`` means the flat state is unstable, and ``v`` is the first buckling mode.
Both senses ``+v`` and ``-v`` are then followed to the end of the ramp (starting below the flat
state's energy, so neither can fall back to it) and the branch of lower energy is kept. A net
symmetric under ``z -> -z`` (no rest curvature, no gravity) has two mirror-image branches of
equal energy; only ``+v`` is followed there and the result says so.

The node nearest the net's centroid is clamped (all six DOF): it removes the rigid motions
and, with ``--gravity``, is where the part is held.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .model import RodModel
from .rods import energy, gradient_hessian, matrix_to_rotvec, rotvec_to_matrix


DEBUG = False

MAX_TURN_RAD = 0.5

# Equilibrium: the out-of-balance forces below this fraction of what the actuation puts on the
# flat start, with the energy no longer falling.
GTOL = 1e-6
RAMP_GTOL = 1e-3  # the same, for the ramp's intermediate steps


@dataclass
class State:
    x: np.ndarray  # (N, 3)
    R: np.ndarray  # (N, 3, 3)

    def copy(self) -> "State":
        return State(self.x.copy(), self.R.copy())

    def moved(self, du: np.ndarray, dtheta: np.ndarray) -> "State":
        return State(self.x + du, np.einsum("nab,nbc->nac", rotvec_to_matrix(dtheta), self.R))


@dataclass
class MorphResult:
    x: np.ndarray  # (N, 3) every model node at equilibrium
    R: np.ndarray  # (N, 3, 3) node frames
    energy_mj: float  # strain energy less the loads' work, N mm = mJ
    converged: bool
    newton_iterations: int
    ramp_steps: int
    branch: str  # "none" (never flat and unstable), "+", "-", "flat" (stayed flat, stable)
    branch_energies_mj: dict = field(default_factory=dict)
    buckling_lambda: float | None = None  # actuation fraction where the flat net first buckles
    clamped_node: int = 0
    time_s: float = 0.0
    notes: list[str] = field(default_factory=list)


class Problem:
    """The model's energy on its free DOFs, with a sparse Hessian of fixed structure."""

    def __init__(self, model: RodModel, clamped: list[int], node_force_n: np.ndarray | None = None):
        self.model = model
        n_nodes = len(model.nodes)
        self.n_dof = 6 * n_nodes
        fixed = np.zeros(self.n_dof, bool)
        for c in clamped:
            fixed[6 * c:6 * c + 6] = True
        self.free = np.flatnonzero(~fixed)
        self.index = -np.ones(self.n_dof, np.int64)
        self.index[self.free] = np.arange(len(self.free))
        self.force = np.zeros((n_nodes, 3)) if node_force_n is None else np.asarray(node_force_n, float)
        conn = model.el.conn
        dofs = np.concatenate([6 * conn[:, [0]] + np.arange(6), 6 * conn[:, [1]] + np.arange(6)], axis=1)
        self.el_dofs = dofs  # (m, 12)
        fr = self.index[dofs]
        rows = np.repeat(fr[:, :, None], 12, axis=2)
        cols = np.repeat(fr[:, None, :], 12, axis=1)
        keep = (rows >= 0) & (cols >= 0)
        self.keep = keep.ravel()
        nf = len(self.free)
        keys = rows.ravel()[self.keep] * nf + cols.ravel()[self.keep]
        uniq, self.inv = np.unique(keys, return_inverse=True)
        self.nnz = len(uniq)
        self.indices = (uniq % nf).astype(np.int32)
        self.indptr = np.r_[0, np.cumsum(np.bincount(uniq // nf, minlength=nf))].astype(np.int32)
        self.size = float(np.ptp(model.nodes, axis=0).max()) or 1.0
        self.g_ref = 0.0  # a force scale of the problem: see set_force_scale

    def set_force_scale(self, rest) -> None:
        """The generalised force the full actuation (and the loads) put on the flat start."""
        s = State(self.model.nodes.copy(), np.tile(np.eye(3), (len(self.model.nodes), 1, 1)))
        _, g, _ = self.assemble(s, rest)
        self.g_ref = float(max(np.linalg.norm(g), np.linalg.norm(self.force)))

    def total_energy(self, s: State, rest) -> float:
        with np.errstate(all="ignore"):
            e = float(energy(self.model.el, s.x, s.R, rest).sum() - np.sum(self.force * s.x))
        return e if np.isfinite(e) else np.inf

    def assemble(self, s: State, rest):
        e, g, H = gradient_hessian(self.model.el, s.x, s.R, rest)
        grad = np.bincount(self.el_dofs.ravel(), weights=g.ravel(), minlength=self.n_dof)
        grad.reshape(-1, 6)[:, :3] -= self.force
        data = np.bincount(self.inv, weights=H.ravel()[self.keep], minlength=self.nnz)
        nf = len(self.free)
        K = sp.csc_matrix((data, self.indices, self.indptr), shape=(nf, nf))  # symmetric: CSR == CSC
        return float(e.sum() - np.sum(self.force * s.x)), grad[self.free], K

    def step_state(self, s: State, dq_free: np.ndarray, alpha: float = 1.0) -> State:
        dq = np.zeros(self.n_dof)
        dq[self.free] = alpha * dq_free
        dq = dq.reshape(-1, 6)
        return s.moved(dq[:, :3], dq[:, 3:])


def newton(prob: Problem, s: State, rest, *, max_iter: int = 40, tol: float = 1e-9, gtol: float | None = None):
    """Minimise the energy from ``s``; returns (state, energy, converged, iterations).

    Levenberg-Marquardt damped Newton: ``(K + mu D) dq = -g`` with ``D`` the diagonal of ``K``.
    A step along which the quadratic model does not descend (``K`` indefinite there, past a
    buckling point) raises ``mu``; a step the energy confirms lowers it again, so close to a
    stable equilibrium this is plain Newton and converges quadratically.
    """
    tol_u = tol * prob.size
    mu = 0.0
    E = prob.total_energy(s, rest)
    for it in range(1, max_iter + 1):
        E, g, K = prob.assemble(s, rest)
        if not np.any(g):
            return s, E, True, it
        diag = np.abs(K.diagonal())
        diag[diag == 0] = 1.0
        D = sp.diags(diag, format="csc")
        accepted = False
        for _ in range(12):
            dq = _solve(K if mu == 0.0 else (K + mu * D).tocsc(), g)
            if dq is not None:
                slope = float(g @ dq)
                pred = -(slope + 0.5 * float(dq @ (K @ dq)))
                if slope < 0 and pred > 0:
                    # No frame turns more than MAX_TURN_RAD in one step: a long rotation step can
                    # land beyond where the element strains are meaningful.
                    alpha = alpha0 = min(1.0, MAX_TURN_RAD / max(_max_turn(prob, dq), 1e-300))
                    for _ in range(8):
                        trial = prob.step_state(s, dq, alpha)
                        E_try = prob.total_energy(trial, rest)
                        # Near convergence the change is below the energy's rounding: take the step.
                        if E_try <= E + 1e-4 * alpha * slope + 1e-13 * abs(E) + 1e-15:
                            accepted = True
                            break
                        alpha *= 0.5
                    if accepted:
                        if DEBUG:
                            print("  it", it, "E", E, "|g|", np.linalg.norm(g), "mu", mu, "alpha", alpha)
                        if alpha < alpha0:  # backtracked: the model was too optimistic
                            mu = max(10 * mu, 1e-5)
                        elif alpha0 == 1.0 and (E - E_try) >= 0.5 * pred:
                            mu = 0.0 if mu < 1e-5 else mu / 10.0
                        break
            mu = max(10.0 * mu, 1e-5)
        if not accepted:
            return s, E, False, it
        drop = E - E_try
        s, E = trial, E_try
        if alpha == 1.0 and _small_step(prob, dq, tol_u, tol):
            return s, E, True, it
        # A soft mode (a flex of the net its bending barely resists) lets the steps stay long while
        # the forces and the energy no longer change: that is equilibrium too.
        if prob.g_ref and np.linalg.norm(g) <= (gtol or GTOL) * prob.g_ref and drop <= 1e-8 * max(abs(E), 1e-12):
            return s, E, True, it
        if gtol is not None and prob.g_ref and np.linalg.norm(g) <= gtol * prob.g_ref:
            return s, E, True, it
    return s, E, False, max_iter


def _max_turn(prob: Problem, dq: np.ndarray) -> float:
    full = np.zeros(prob.n_dof)
    full[prob.free] = dq
    return float(np.linalg.norm(full.reshape(-1, 6)[:, 3:], axis=1).max(initial=0.0))


def _small_step(prob: Problem, dq: np.ndarray, tol_u: float, tol_r: float) -> bool:
    full = np.zeros(prob.n_dof)
    full[prob.free] = dq
    full = full.reshape(-1, 6)
    return bool(np.abs(full[:, :3]).max(initial=0) <= tol_u and np.abs(full[:, 3:]).max(initial=0) <= tol_r)


def _solve(A, g):
    try:
        dq = _lu(A).solve(-g)
    except RuntimeError:  # singular
        return None
    return dq if np.all(np.isfinite(dq)) else None


def _lu(A):
    # The matrix is symmetric: a symmetric ordering and diagonal pivots halve the fill and the time.
    return splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def clamp_node(model: RodModel) -> int:
    """The pattern vertex nearest the centroid of the vertices."""
    v = model.nodes[:model.n_vertices]
    return int(np.argmin(np.linalg.norm(v - v.mean(axis=0), axis=1)))


def gravity_forces(model: RodModel, bath_density_g_cm3: float) -> np.ndarray:
    """Net weight in the bath (material less the liquid it displaces), lumped at element ends, N.

    A porous block's voids fill with the bath: only its solid fraction weighs and displaces.
    """
    net = (model.material.density_g_cm3 - bath_density_g_cm3) * model.density * 1e-6 * 9.81  # N / mm^3
    w = net * model.width_mm * model.height_mm * model.arc_mm
    f = np.zeros((len(model.nodes), 3))
    np.add.at(f[:, 2], model.el.conn[:, 0], -0.5 * w)
    np.add.at(f[:, 2], model.el.conn[:, 1], -0.5 * w)
    return f


@dataclass
class _Branch:
    state: State
    energy: float
    name: str
    lam: float = 0.0
    prev: State | None = None  # the equilibrium one ramp step before, for the secant predictor
    prev_lam: float = 0.0


def _predict(b: _Branch, lam: float) -> State:
    """Secant extrapolation of the branch to ``lam`` (positions and frames alike)."""
    if b.prev is None or b.lam <= b.prev_lam:
        return b.state.copy()
    # At most one step's worth of change: the post-buckled branch curves, a longer secant overshoots.
    f = min((lam - b.lam) / (b.lam - b.prev_lam), 1.0)
    dtheta = matrix_to_rotvec(np.einsum("nab,ncb->nac", b.state.R, b.prev.R)) * f
    return b.state.moved(f * (b.state.x - b.prev.x), dtheta)


def ramp_schedule(steps) -> list[float]:
    """Actuation fractions to solve at: ``steps`` uniform steps, or the given increasing fractions."""
    if isinstance(steps, int):
        return [k / steps for k in range(1, steps + 1)]
    out = [float(v) for v in steps]
    if not out or out[-1] != 1.0 or any(b <= a for a, b in zip(out, out[1:])) or out[0] <= 0:
        raise ValueError(f"a ramp must rise to 1.0: {steps}")
    return out


# A shrinking net buckles early: a first small step finds its buckling while the buckled state is
# still close to flat (cheap to reach); the secant predictor then carries the branch in long steps.
DEFAULT_RAMP = (0.0625, 0.25, 1.0)


def solve_morph(model: RodModel, *, steps=DEFAULT_RAMP, node_force_n: np.ndarray | None = None,
                clamped: list[int] | None = None, start_from: State | None = None,
                max_halvings: int = 6) -> MorphResult:
    """Ramp the actuation from flat to full and return the lowest-energy equilibrium found.

    ``start_from`` (for example :func:`state_on_target`) adds one more candidate: the
    equilibrium Newton reaches at full actuation from that state.
    """
    t0 = time.perf_counter()
    clamp = [clamp_node(model)] if clamped is None else list(clamped)
    prob = Problem(model, clamp, node_force_n)
    prob.set_force_scale(model.rest(1.0))
    s = State(model.nodes.copy(), np.tile(np.eye(3), (len(model.nodes), 1, 1)))
    symmetric = (not np.any(model.rest_bend_rad) and not np.any(prob.force) and model.flat_in_plane)
    res = MorphResult(x=s.x, R=s.R, energy_mj=0.0, converged=True, newton_iterations=0, ramp_steps=0,
                      branch="none", clamped_node=clamp[0] if clamp else -1)
    k0 = None
    branches = [_Branch(s, 0.0, "none")]
    schedule = ramp_schedule(steps)
    lam = 0.0
    while lam < 1.0 - 1e-12:
        target = next((v for v in schedule if v > lam + 1e-12), 1.0)
        stepped = []
        # Steps on the way only need to keep to their branch: a looser balance saves iterations.
        gtol = None if target >= 1.0 else RAMP_GTOL
        for b in branches:
            new, E, conv, its = newton(prob, _predict(b, target), model.rest(target), gtol=gtol)
            res.newton_iterations += its
            if not conv and b.prev is not None:  # the predictor overshot: start from the last equilibrium
                new, E, conv, its = newton(prob, b.state.copy(), model.rest(target), gtol=gtol)
                res.newton_iterations += its
            if not conv:
                break
            stepped.append(_Branch(new, E, b.name, target, b.state, b.lam))
        if len(stepped) < len(branches):
            if max_halvings <= 0:
                res.converged = False
                res.notes.append(f"Newton did not converge at actuation {target:.3f}; the shape given is "
                                 f"the equilibrium at {lam:.3f}")
                break
            max_halvings -= 1
            schedule = sorted(set(schedule) | {0.5 * (lam + target)})
            continue
        lam, branches = target, stepped
        res.ramp_steps += 1
        only = branches[0]
        if len(branches) == 1 and only.name in ("none", "flat") and model.flat_in_plane \
                and _is_flat(only.state, prob.size):
            if k0 is None:
                k0 = _oop_block(prob, s, model.rest(0.0))
            split = _buckle(prob, only.state, model.rest(lam), k0, symmetric)
            if split is None:
                only.name = "flat"
            else:
                res.buckling_lambda = lam
                branches = []
                for st, name in split:
                    new, E, conv, its = newton(prob, st, model.rest(lam), max_iter=80, gtol=RAMP_GTOL)
                    res.newton_iterations += its
                    if not conv:
                        res.converged = False
                        res.notes.append(f"Newton did not settle the buckled branch {name} at actuation {lam:.3f} "
                                         f"in {its} iterations; the ramp went on from where it stopped")
                    branches.append(_Branch(new, E, name, lam))
    found = [(b.state, b.energy, b.name) for b in branches] if lam >= 1.0 - 1e-12 else []
    if start_from is not None:
        new, E, conv, its = newton(prob, start_from.copy(), model.rest(1.0), max_iter=60)
        res.newton_iterations += its
        if conv:
            found.append((new, E, "target"))
        else:
            res.notes.append("Newton from the target shape did not converge; that candidate is left out")
    if not found and branches:  # the ramp stopped early: give its last equilibrium
        found = [(b.state, b.energy, b.name) for b in branches]
    if found:
        best = min(found, key=lambda f: f[1])
        res.x, res.R, res.energy_mj, res.branch = best[0].x, best[0].R, float(best[1]), best[2]
        res.branch_energies_mj = {name: float(E) for _, E, name in found}
        if symmetric and res.buckling_lambda is not None:
            res.notes.append("the net is symmetric top to bottom: its other buckling sense is the mirror "
                             "image, of the same energy")
    res.time_s = time.perf_counter() - t0
    return res


def state_on_target(model: RodModel, vertices_3d: np.ndarray) -> State:
    """The net laid on its target: vertices there, beams straight between them, frames turned along.

    Each vertex frame is the rotation that best turns its beams' flat directions into their
    3D directions (Kabsch); inner beam nodes take the frame of their nearer vertex. Each star
    of beams is nearly planar, so the target's mirror image (z -> -z) fits the frames as well:
    of the two, the one where the beams' rest curvature points the right way -- the lower
    energy -- is used.
    """
    best = None
    rest = model.rest(1.0)
    for mirror in (1.0, -1.0):
        st = _laid_on(model, np.asarray(vertices_3d, float) * np.array([1.0, 1.0, mirror]))
        E = float(energy(model.el, st.x, st.R, rest).sum())
        if best is None or E < best[1]:
            best = (st, E)
    return best[0]


def _laid_on(model: RodModel, v3: np.ndarray) -> State:
    Rv = _vertex_frames(model, v3)
    n = model.n_vertices
    x = np.zeros_like(model.nodes)
    R = np.tile(np.eye(3), (len(model.nodes), 1, 1))
    x[:n], R[:n] = v3, Rv
    inner = np.flatnonzero(model.node_edge >= 0)
    e = model.pattern_edges[model.node_edge[inner]]
    f = model.node_rest_frac[inner][:, None]  # actuators shrunk, passive parts at their length
    x[inner] = (1 - f) * v3[e[:, 0]] + f * v3[e[:, 1]]
    R[inner] = np.where((f < 0.5)[:, :, None], Rv[e[:, 0]], Rv[e[:, 1]])
    clamp = clamp_node(model)  # the clamped node where the ramp has it, its frame unturned
    rot = R[clamp].T
    x = (x - x[clamp]) @ rot.T + model.nodes[clamp]
    R = np.einsum("ab,nbc->nac", rot, R)
    return State(x, R)


def _vertex_frames(model: RodModel, v3: np.ndarray):
    """Per vertex, the rotation turning its flat beam directions into the 3D ones and the flat
    normal (z) into the target's normal there (so a straight run of beams gets no twist)."""
    from .fit import vertex_normals

    n = model.n_vertices
    flat = model.nodes[:n]
    edges = model.pattern_edges
    H = np.zeros((n, 3, 3))
    for a, b in ((0, 1), (1, 0)):
        i, j = edges[:, a], edges[:, b]
        df = flat[j] - flat[i]
        d3 = v3[j] - v3[i]
        df /= np.maximum(np.linalg.norm(df, axis=1), 1e-12)[:, None]
        d3 /= np.maximum(np.linalg.norm(d3, axis=1), 1e-12)[:, None]
        np.add.at(H, i, df[:, :, None] * d3[:, None, :])
    normal = vertex_normals(flat[:, :2], v3, edges)
    deg = np.bincount(edges.ravel(), minlength=n).astype(float)
    H += np.maximum(deg, 1.0)[:, None, None] * (np.array([0.0, 0.0, 1.0])[None, :, None] * normal[:, None, :])
    u, _, vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(np.einsum("nba,ncb->nac", vt, u)))
    d[d == 0] = 1.0
    D = np.zeros((n, 3, 3))
    D[:, 0, 0] = D[:, 1, 1] = 1.0
    D[:, 2, 2] = d
    return np.einsum("nba,nbc,ndc->nad", vt, D, u)  # V D U^T


def _is_flat(s: State, size: float) -> bool:
    return bool(np.abs(s.x[:, 2]).max(initial=0) <= 1e-9 * size and np.abs(s.R[:, 2, 2] - 1).max(initial=0) <= 1e-12)


def _oop_dofs(prob: Problem) -> np.ndarray:
    """Free-DOF indices of the out-of-plane motions of a flat net: u_z, theta_x, theta_y."""
    full = np.zeros(prob.n_dof, bool)
    full.reshape(-1, 6)[:, 2:5] = True
    return np.flatnonzero(full[prob.free])


def _oop_block(prob: Problem, s: State, rest):
    _, _, K = prob.assemble(s, rest)
    idx = _oop_dofs(prob)
    return K[idx][:, idx].tocsc()


def _buckle(prob: Problem, s: State, rest, k0, symmetric: bool):
    """Branches past the first buckling of a flat state, or None if it is stable."""
    from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigsh

    idx = _oop_dofs(prob)
    _, _, K = prob.assemble(s, rest)
    kg = (K[idx][:, idx] - k0).tocsc()
    lu = _lu(k0)
    minv = LinearOperator(k0.shape, matvec=lu.solve, dtype=float)
    try:
        v0 = np.random.default_rng(0).standard_normal(k0.shape[0])  # a fixed start: reproducible branches
        vals, vecs = eigsh(kg, k=1, M=k0, Minv=minv, which="SA", tol=1e-6, maxiter=2000, v0=v0)
    except ArpackNoConvergence as exc:
        if not len(exc.eigenvalues):
            return None
        vals, vecs = exc.eigenvalues, exc.eigenvectors
    eta = float(vals[0])
    if 1.0 + eta >= 0.0:
        return None
    mode = np.zeros(len(prob.free))
    mode[idx] = vecs[:, 0]
    uz = mode.copy()
    full = np.zeros(prob.n_dof)
    full[prob.free] = uz
    amp = np.abs(full.reshape(-1, 6)[:, 2]).max()
    if amp <= 0:
        return None
    mode *= 1e-3 * prob.size / amp
    E0 = prob.total_energy(s, rest)
    out = []
    for sign, name in ((1.0, "+"), (-1.0, "-")):
        if symmetric and name == "-":
            break
        # The lowest energy along the mode (doubling amplitudes): Newton starts past the saddle,
        # not next to it where the regularised steps are slow. Below E0, so it cannot go back.
        best, scale = None, 1.0
        for _ in range(12):
            trial = prob.step_state(s, sign * scale * mode)
            E = prob.total_energy(trial, rest)
            if E < E0 and (best is None or E < best[1]):
                best = (trial, E)
            elif best is not None:
                break
            scale *= 2.0
        if best is None:
            scale = 0.5
            for _ in range(20):
                trial = prob.step_state(s, sign * scale * mode)
                if prob.total_energy(trial, rest) < E0:
                    best = (trial, 0.0)
                    break
                scale *= 0.5
        if best is not None:
            out.append((best[0], name))
    return out or None
