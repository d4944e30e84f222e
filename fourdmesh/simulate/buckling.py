"""Where a flat net buckles, and the two senses of its first buckling mode."""

from __future__ import annotations

import numpy as np

from .newton import Problem, State, lu_factor


def is_flat(s: State, size: float) -> bool:
    return bool(np.abs(s.x[:, 2]).max(initial=0) <= 1e-9 * size and np.abs(s.R[:, 2, 2] - 1).max(initial=0) <= 1e-12)


def _oop_dofs(prob: Problem) -> np.ndarray:
    """Free-DOF indices of the out-of-plane motions of a flat net: u_z, theta_x, theta_y."""
    full = np.zeros(prob.n_dof, bool)
    full.reshape(-1, 6)[:, 2:5] = True
    return np.flatnonzero(full[prob.free])


def oop_block(prob: Problem, s: State, rest):
    _, _, K = prob.assemble(s, rest)
    idx = _oop_dofs(prob)
    return K[idx][:, idx].tocsc()


def buckle(prob: Problem, s: State, rest, k0, symmetric: bool):
    """Branches past the first buckling of a flat state, or None if it is stable."""
    from scipy.sparse.linalg import ArpackNoConvergence, LinearOperator, eigsh

    idx = _oop_dofs(prob)
    _, _, K = prob.assemble(s, rest)
    kg = (K[idx][:, idx] - k0).tocsc()
    lu = lu_factor(k0)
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
