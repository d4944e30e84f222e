"""Static equilibrium of the rod network: Newton on sparse matrices, ramped actuation, branch choice.

The actuation is ramped from the flat print (``lam = 0``) to its full value (``lam = 1``);
each step is solved by Newton's method with the exact Hessian (:mod:`.rods`), a sparse LU
factorisation (scipy SuperLU) and a backtracking line search on the total energy. Where the
Hessian is indefinite (past a buckling point) the step is damped (Levenberg-Marquardt: a
multiple of the diagonal added) until it descends, so the solver only ever goes downhill. The
ramp (``DEFAULT_RAMP``) takes a small first step, where a shrinking net first buckles, then long
ones carried by a secant predictor.

A shrinkage pattern stays exactly flat while it shrinks in its plane -- the flat state is an
equilibrium by symmetry -- until it buckles. After each ramp step that is still flat, the
linearised buckling problem ``(K_g) v = eta K_0 v`` of the out-of-plane DOFs is solved
(``K_0`` the bending stiffness of the unloaded flat net, ``K_g`` what the in-plane stresses
add): ``1 + eta < 0`` means the flat state is unstable, and ``v`` is the first buckling mode.
Both senses ``+v`` and ``-v`` are then followed to the end of the ramp (starting below the flat
state's energy, so neither can fall back to it) and the branch of lower energy is kept. A net
symmetric under ``z -> -z`` (no rest curvature, no gravity) has two mirror-image branches of
equal energy; only ``+v`` is followed there and the result says so.

The node nearest the net's centroid is clamped (all six DOF; one per part of a net in pieces):
it removes the rigid motions and, with ``--gravity``, is where the part is held.

Modules: :mod:`.newton` (the damped Newton solver), :mod:`.buckling` (the flat net's first
buckling mode), :mod:`.start` (a start laid on the target, an optional extra candidate).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .buckling import buckle, is_flat, oop_block
from .model import RodModel
from .newton import RAMP_GTOL, Problem, State, clamp_nodes, newton
from .rods import matrix_to_rotvec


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


def gravity_forces(model: RodModel, bath_density_g_cm3: float) -> np.ndarray:
    """Net weight in the bath (material less the liquid it displaces), lumped at element ends, N.

    A porous block's voids fill with the bath: only its solid fraction weighs and displaces.
    """
    frac = model.density if model.solid_fraction is None else model.solid_fraction
    net = (model.material.density_g_cm3 - bath_density_g_cm3) * frac * 1e-6 * 9.81  # N / mm^3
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
    # Secant in sqrt(lam): past buckling a shrinking net's deflection grows like the square root of
    # its strain (its curvature like sqrt(K), K ~ strain); at most twice the last step's change.
    r0, r1, r2 = np.sqrt(b.prev_lam), np.sqrt(b.lam), np.sqrt(lam)
    f = min((r2 - r1) / (r1 - r0), 2.0)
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
    clamp = clamp_nodes(model) if clamped is None else list(clamped)
    prob = Problem(model, clamp, node_force_n)
    prob.set_force_scale(model.rest(1.0))
    s = State(model.nodes.copy(), np.tile(np.eye(3), (len(model.nodes), 1, 1)))
    symmetric = (not np.any(model.rest_bend_rad) and not np.any(prob.force) and model.flat_in_plane
                 and (model.rest_twist_rad is None or not np.any(model.rest_twist_rad)))
    res = MorphResult(x=s.x, R=s.R, energy_mj=0.0, converged=True, newton_iterations=0, ramp_steps=0,
                      branch="none", clamped_node=clamp[0] if clamp else -1)
    k0 = None
    branches = [_Branch(s, 0.0, "none")]
    schedule = ramp_schedule(steps)
    lam = 0.0
    while lam < 1.0 - 1e-12:
        target = next((v for v in schedule if v > lam + 1e-12), 1.0)
        stepped = []
        # Steps on the way only need to keep to their branch: a looser balance saves iterations --
        # relative to the forces of that step's own actuation (a fraction of the full one), or an
        # early step's buckled branch is taken as settled while it is still far from it.
        gtol = None if target >= 1.0 else RAMP_GTOL * target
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
                and is_flat(only.state, prob.size):
            if k0 is None:
                k0 = oop_block(prob, s, model.rest(0.0))
            split = buckle(prob, only.state, model.rest(lam), k0, symmetric)
            if split is None:
                only.name = "flat"
            else:
                res.buckling_lambda = lam
                branches = []
                for st, name in split:
                    new, E, conv, its = newton(prob, st, model.rest(lam), max_iter=80, gtol=RAMP_GTOL * lam)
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

