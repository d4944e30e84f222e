"""Newton's method on the rod network's energy: sparse Hessian, damping, line search.

Each iteration assembles the exact Hessian (:mod:`.rods`) on the free DOFs into a sparse
matrix of fixed structure, factorises it (scipy SuperLU, symmetric ordering) and takes a
Levenberg-Marquardt damped step with a backtracking line search on the total energy, so the
solver only ever goes downhill -- also where the Hessian is indefinite, past a buckling point.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu

from .model import RodModel
from .rods import energy, gradient_hessian, rotvec_to_matrix

_log = logging.getLogger(__name__)  # the iterations at DEBUG level (only the faces print)

MAX_TURN_RAD = 0.5

# A Newton step whose energy drop is this close to the quadratic model's is in the fast regime:
# the next steps reuse its factorisation.
CHORD_RATIO = 0.9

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
    reuse = None  # a factorisation that has just given a near-quadratic step
    gprev, chords = np.inf, 0
    for it in range(1, max_iter + 1):
        E, g, K = prob.assemble(s, rest)
        if not np.any(g):
            return s, E, True, it
        gnorm = float(np.linalg.norm(g))
        # Reuse only while the forces fall fast (the Newton regime), and twice at most in a row.
        if reuse is not None and (gnorm > 0.25 * gprev or chords >= 2):
            reuse = None
        gprev = gnorm
        if reuse is not None:
            # Chord step: the last factorisation again (a solve instead of a factorisation), kept
            # only while the energy falls as the quadratic model says.
            chord = _chord_step(prob, s, rest, E, g, K, reuse)
            if chord is not None:
                dq, trial, E_try, good = chord
                reuse, chords = (reuse if good else None), chords + 1
                drop = E - E_try
                s, E = trial, E_try
                if _small_step(prob, dq, tol_u, tol) or _balanced(prob, gnorm, drop, E, gtol):
                    return s, E, True, it
                continue
            reuse = None
        chords = 0
        diag = np.abs(K.diagonal())
        diag[diag == 0] = 1.0
        D = sp.diags(diag, format="csc")
        accepted = False
        for _ in range(12):
            lu = _factor(K if mu == 0.0 else (K + mu * D).tocsc())
            dq = None if lu is None else lu.solve(-g)
            if dq is not None and not np.all(np.isfinite(dq)):
                dq = None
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
                        if _log.isEnabledFor(logging.DEBUG):
                            _log.debug("it %d E %g |g| %g mu %g alpha %g", it, E, np.linalg.norm(g), mu, alpha)
                        if alpha < alpha0:  # backtracked: the model was too optimistic
                            mu = max(10 * mu, 1e-5)
                        elif alpha0 == 1.0 and (E - E_try) >= 0.5 * pred:
                            if mu == 0.0 and (E - E_try) >= CHORD_RATIO * pred:
                                reuse = lu
                            mu = 0.0 if mu < 1e-5 else mu / 10.0
                        break
            mu = max(10.0 * mu, 1e-5)
        if not accepted:
            return s, E, False, it
        drop = E - E_try
        s, E = trial, E_try
        if alpha == 1.0 and _small_step(prob, dq, tol_u, tol):
            return s, E, True, it
        if _balanced(prob, gnorm, drop, E, gtol):
            return s, E, True, it
    return s, E, False, max_iter


def _balanced(prob: Problem, gnorm: float, drop: float, E: float, gtol: float | None) -> bool:
    """Equilibrium by the forces. A soft mode (a flex of the net its bending barely resists) lets
    the steps stay long while the forces and the energy no longer change: that is equilibrium too."""
    if not prob.g_ref:
        return False
    if gnorm <= (gtol or GTOL) * prob.g_ref and drop <= 1e-8 * max(abs(E), 1e-12):
        return True
    return gtol is not None and gnorm <= gtol * prob.g_ref


def _max_turn(prob: Problem, dq: np.ndarray) -> float:
    full = np.zeros(prob.n_dof)
    full[prob.free] = dq
    return float(np.linalg.norm(full.reshape(-1, 6)[:, 3:], axis=1).max(initial=0.0))


def _small_step(prob: Problem, dq: np.ndarray, tol_u: float, tol_r: float) -> bool:
    full = np.zeros(prob.n_dof)
    full[prob.free] = dq
    full = full.reshape(-1, 6)
    return bool(np.abs(full[:, :3]).max(initial=0) <= tol_u and np.abs(full[:, 3:]).max(initial=0) <= tol_r)


def _factor(A):
    try:
        return lu_factor(A)
    except RuntimeError:  # singular
        return None


def _chord_step(prob: Problem, s: State, rest, E, g, K, lu):
    """A full step with an older factorisation, if the energy confirms it: (dq, state, E, good)."""
    dq = lu.solve(-g)
    if not np.all(np.isfinite(dq)):
        return None
    slope = float(g @ dq)
    pred = -(slope + 0.5 * float(dq @ (K @ dq)))
    if not (slope < 0 and pred > 0) or _max_turn(prob, dq) > MAX_TURN_RAD:
        return None
    trial = prob.step_state(s, dq)
    E_try = prob.total_energy(trial, rest)
    if not E_try <= E + 1e-4 * slope + 1e-13 * abs(E) + 1e-15:
        return None
    return dq, trial, E_try, (E - E_try) >= CHORD_RATIO * pred


def lu_factor(A):
    # The matrix is symmetric: a symmetric ordering and diagonal pivots halve the fill and the time.
    return splu(A, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True})


def clamp_node(model: RodModel) -> int:
    """The pattern vertex nearest the centroid of the vertices."""
    return clamp_nodes(model)[0]


def clamp_nodes(model: RodModel) -> list[int]:
    """One node per connected part of the net, nearest its centroid (the biggest part first):
    each part's rigid motion is removed, and a part that does not touch the others stays put."""
    from scipy.sparse.csgraph import connected_components

    n = len(model.nodes)
    conn = model.el.conn
    graph = sp.coo_matrix((np.ones(len(conn)), (conn[:, 0], conn[:, 1])), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    sizes = np.bincount(label, minlength=count)
    out = []
    for part in np.argsort(-sizes, kind="stable"):
        members = np.flatnonzero(label == part)
        verts = members[members < model.n_vertices]
        pick = verts if len(verts) else members
        centre = model.nodes[pick].mean(axis=0)
        out.append(int(pick[np.argmin(np.linalg.norm(model.nodes[pick] - centre, axis=1))]))
    return out
