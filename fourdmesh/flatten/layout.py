"""The shrink-budget layout (shrinkage method): move the flat vertices so that no edge needs
more shrink than its actuator room gives.

The conformal map (SCP, :mod:`fourdmesh.flatten.shrinkage`) keeps angles and spends the
shrink unevenly: on a spherical cap of half-angle phi its rim edges need sec^2(phi/2) while
the centre needs nothing. What an edge can shrink is its own: ``(1 - alpha) * room``, where
the room is the flat length less what the joints and passive ends take (``lost_mm``, about
constant per edge). Edge e is feasible when

    l1 <= l0 <= (l1 - (1 - alpha) c) / alpha                       (c = lost_mm)

and its *ratio* -- required over available shrink, ``(l0 - l1) / ((1 - alpha)(l0 - c))`` --
is at most 1. The layout minimises the worst ratio, starting from SCP, under:

* every edge extended: l0 >= l1 (the material only shrinks), min l0/l1 = 1 afterwards as SCP;
* no flipped triangle;
* every angle between two beams at a joint (a triangle corner) within ``ANGLE_BOUND_DEG`` of
  its angle on the surface: the joints are printed blocks, so a flat angle that differs from
  the target must be turned by the joint itself while the part morphs.

Solver: a local-global iteration over numpy arrays (as ARAP). Local step: each edge's target
vector is its current direction at its length clamped into [l1, u(rho)] (u the upper bound
above for a target ratio rho); each triangle's target is its surface shape under the
similarity (rotation and scale) closest to its current flat shape -- the conformal term that
holds the angles. Global step: one sparse, prefactored linear solve for the positions that
match all targets in the least-squares sense. Target ratios are lowered until the result
stops improving; the conformal term's weight is raised until the angle bound holds.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

# A joint is a porous block two line widths across (fourdmesh.pattern.joints); the paper lets its
# plasticity absorb what the flat pattern gets wrong ("deviations ... are absorbed by the
# plasticity of the material"). The bound is what the best shrink-only layout of a 60-degree
# cap needs: its equidistant layout (radial lengths kept, the rim stretched by phi / sin phi,
# the least any layout can do there) turns angles by up to 2 asin((k - 1)/(k + 1)) = 10.9
# degrees for k = 1.209, and a coarse mesh's corners add a degree or two (SCP itself is 5-8
# degrees off on 40 mm triangles). Where SCP is already further off, its own error is the
# bound (the layout never makes a corner worse than the conformal map did beyond it).
ANGLE_BOUND_DEG = 12.0

_START_WEIGHT = 0.02  # the conformal term's weight against the length term, before reweighting
# Target worst ratios, each pass started where the last one ended; a pass whose angles go past
# the bound is not taken, and its offending triangles get four times the weight.
_TARGETS = (1.0, 0.95, 0.9, 0.9, 0.85, 0.85, 0.8, 0.8)
_ITERS = 40


@dataclass(frozen=True)
class LayoutStats:
    """What the layout changed (ratios: required / available shrink; 1 = the edge's whole room)."""

    conformal_worst_ratio: float
    worst_ratio: float
    conformal_margin_mm: float  # min over edges of available - required shrink (< 0: infeasible)
    margin_mm: float
    conformal_infeasible: int
    infeasible: int
    max_angle_change_deg: float
    angle_bound_deg: float
    conformal_weight: float
    iterations: int
    time_s: float
    improved: bool  # False: SCP kept (nothing better within the bounds)


def edge_ratio(l0, l1, lost_mm, alpha) -> np.ndarray:
    """Required over available shrink per edge (inf where nothing is left for an actuator)."""
    room = np.asarray(l0) - np.asarray(lost_mm)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = (np.asarray(l0) - l1) / ((1 - alpha) * room)
    return np.where(room > 1e-9, r, np.where(np.asarray(l0) - l1 > 1e-9, np.inf, 0.0))


def margin_mm(l0, l1, lost_mm, alpha) -> np.ndarray:
    return (1 - alpha) * np.maximum(np.asarray(l0) - lost_mm, 0.0) - (np.asarray(l0) - l1)


def upper_length(l1, lost_mm, alpha, rho) -> np.ndarray:
    """The longest flat length at which an edge's ratio is still rho."""
    k = rho * (1 - alpha)
    return np.maximum((l1 - k * lost_mm) / (1 - k), l1)


def corner_angles(P: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(f, 3) interior angle at each corner of each triangle (2D or 3D positions)."""
    out = np.empty((len(F), 3))
    for k in range(3):
        a = P[F[:, (k + 1) % 3]] - P[F[:, k]]
        b = P[F[:, (k + 2) % 3]] - P[F[:, k]]
        cos = (a * b).sum(axis=1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
        out[:, k] = np.arccos(np.clip(cos, -1.0, 1.0))
    return out


def _signed_areas(uv: np.ndarray, F: np.ndarray) -> np.ndarray:
    a, b, c = uv[F[:, 0]], uv[F[:, 1]], uv[F[:, 2]]
    return 0.5 * ((b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0]))


def _local_triangles(V3: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(f, 3) complex: each surface triangle laid in its own plane (isometric), centred."""
    p0, p1, p2 = V3[F[:, 0]], V3[F[:, 1]], V3[F[:, 2]]
    e1, e2 = p1 - p0, p2 - p0
    l1 = np.linalg.norm(e1, axis=1)
    x = e1 / l1[:, None]
    z2 = (e2 * x).sum(axis=1)
    y2 = np.linalg.norm(np.cross(x, e2), axis=1)
    z = np.stack([np.zeros(len(F)), l1 + 0j, z2 + 1j * y2], axis=1)
    return z - z.mean(axis=1, keepdims=True)


class _Solver:
    """Prefactored global step for one set of conformal weights (one per triangle)."""

    def __init__(self, n: int, edges: np.ndarray, F: np.ndarray, tri_weight: np.ndarray):
        m = len(edges)
        pairs = np.vstack([edges, F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])  # row: x_j - x_i
        w = np.r_[np.ones(m), np.tile(tri_weight, 3)]
        rows = np.arange(len(pairs))
        D = sp.csr_matrix((np.r_[-np.ones(len(pairs)), np.ones(len(pairs))],
                           (np.r_[rows, rows], np.r_[pairs[:, 0], pairs[:, 1]])), shape=(len(pairs), n))
        self.DtW = (D.T @ sp.diags(w)).tocsr()
        A = (self.DtW @ D).tocsc()
        self.DtW_c = self.DtW.astype(complex)  # the targets are complex: made once, not per step
        # The positions are defined up to a translation: a tiny pull to the start fixes it.
        self.reg = 1e-9 * float(A.diagonal().max())
        self.solve = spla.factorized((A + self.reg * sp.identity(n, format="csc")).tocsc())

    def step(self, targets: np.ndarray, anchor: np.ndarray) -> np.ndarray:
        rhs = self.DtW_c @ targets + self.reg * anchor
        return self.solve(rhs.real) + 1j * self.solve(rhs.imag)


def _iterate(solver: _Solver, z: np.ndarray, edges, F, tri3, l1, upper, iters: int) -> np.ndarray:
    # A few hundred tiny solves: what does not change from one to the next is made once, and each
    # step writes its targets into one buffer (the same numbers as concatenating them).
    conj3, norm3 = np.conj(tri3), (np.abs(tri3) ** 2).sum(axis=1)
    head, tail = edges[:, 1], edges[:, 0]
    m, f = len(edges), len(F)
    targets = np.empty(m + 3 * f, dtype=complex)
    t_edge, t01, t12, t20 = targets[:m], targets[m:m + f], targets[m + f:m + 2 * f], targets[m + 2 * f:]
    for _ in range(iters):
        d = z[head] - z[tail]
        length = np.abs(d)
        want = np.minimum(np.maximum(length, l1), upper)  # np.clip's numbers, without its overhead
        np.multiply(d / np.maximum(length, 1e-300), want, out=t_edge)
        # Similarity closest to the current flat triangle: a = sum conj(p) x / sum |p|^2.
        x = z[F]
        xc = x - x.mean(axis=1, keepdims=True)
        a = (conj3 * xc).sum(axis=1) / norm3
        shaped = a[:, None] * tri3
        np.subtract(shaped[:, 1], shaped[:, 0], out=t01)
        np.subtract(shaped[:, 2], shaped[:, 1], out=t12)
        np.subtract(shaped[:, 0], shaped[:, 2], out=t20)
        z = solver.step(targets, z)
    return z


def optimise_layout(uv: np.ndarray, V3: np.ndarray, F: np.ndarray, edges: np.ndarray, l1: np.ndarray,
                    lost_mm: np.ndarray, alpha: float, *, angle_bound_deg: float = ANGLE_BOUND_DEG,
                    iterations: int = _ITERS) -> tuple[np.ndarray, LayoutStats]:
    """Flat positions (n, 2) with the smallest worst ratio found, scaled so min l0/l1 = 1."""
    t0 = time.perf_counter()
    ang3 = corner_angles(V3, F)
    tri3 = _local_triangles(V3, F)
    bound = math.radians(angle_bound_deg)

    def measure(z):
        xy = np.column_stack([z.real, z.imag])
        l0 = np.abs(z[edges[:, 1]] - z[edges[:, 0]])
        xy = xy / float((l0 / l1).min())  # every edge extended, the shortest relative one exactly
        l0 = l0 / float((l0 / l1).min())
        worst = float(edge_ratio(l0, l1, lost_mm, alpha).max(initial=0.0))
        ok = (_signed_areas(xy, F) > 0).all() and \
            float(np.abs(corner_angles(xy, F) - ang3).max(initial=0.0)) <= bound + 1e-9
        return xy, l0, worst, ok

    z0 = uv[:, 0] + 1j * uv[:, 1]
    xy0, l00, worst0, _ = measure(z0)
    best = (worst0, xy0, 0.0)
    # Where SCP itself is further off than the bound (coarse meshes), its own error is the bound.
    allowed = np.maximum(bound, np.abs(corner_angles(xy0, F) - ang3)).max(axis=1)
    weight = np.full(len(F), _START_WEIGHT)
    z, total, solver = z0, 0, None
    for rho in _TARGETS:
        if solver is None:  # the same weights make the same system: factorised again only when they change
            solver = _Solver(len(uv), edges, F, weight)
        z = _iterate(solver, z, edges, F, tri3, l1, upper_length(l1, lost_mm, alpha, rho), iterations)
        total += iterations
        xy, l0, worst, _ = measure(z)
        over = np.abs(corner_angles(xy, F) - ang3).max(axis=1) > allowed + 1e-9
        flipped = _signed_areas(xy, F) <= 0
        if not (over.any() or flipped.any()) and worst < best[0] - 1e-9:
            best = (worst, xy, float(weight.mean()))
        # Triangles that turned too far hold their shape harder from here on.
        if (over | flipped).any():
            weight[over | flipped] *= 4.0
            solver = None
    worst, xy, mean_weight = best
    l0 = np.linalg.norm(xy[edges[:, 1]] - xy[edges[:, 0]], axis=1)
    ratio0 = edge_ratio(l00, l1, lost_mm, alpha)
    ratio = edge_ratio(l0, l1, lost_mm, alpha)
    stats = LayoutStats(
        conformal_worst_ratio=float(worst0), worst_ratio=float(worst),
        conformal_margin_mm=float(margin_mm(l00, l1, lost_mm, alpha).min(initial=np.inf)),
        margin_mm=float(margin_mm(l0, l1, lost_mm, alpha).min(initial=np.inf)),
        conformal_infeasible=int((ratio0 > 1 + 1e-9).sum()), infeasible=int((ratio > 1 + 1e-9).sum()),
        max_angle_change_deg=float(np.degrees(np.abs(corner_angles(xy, F) - ang3).max(initial=0.0))),
        angle_bound_deg=float(angle_bound_deg), conformal_weight=float(mean_weight), iterations=total,
        time_s=time.perf_counter() - t0, improved=mean_weight > 0)
    return xy, stats


def budget_layout(flat, faces: np.ndarray, alpha: float, beam_width_mm: float, profile, *,
                  angle_bound_deg: float = ANGLE_BOUND_DEG, passes: int = 2):
    """The FlatMesh of SCP re-laid for the shrink budget, and its :class:`LayoutStats`.

    What an edge loses to its joints depends on the angles between the beams, which the
    layout changes (a little): it is measured on the conformal map, and again on the first
    result for a second pass.
    """
    from dataclasses import replace

    from ..pattern.actuate import beam_room
    from .shrinkage import min_ratio_scale

    l1 = np.asarray(flat.target_length_mm, dtype=float)
    xy, first, stats = flat.vertices, None, None
    t0 = time.perf_counter()
    for _ in range(passes):
        current = replace(flat, vertices=xy)
        _, room = beam_room(current, beam_width_mm, profile, blocks=False)
        lost = current.flat_length_mm - room
        xy, stats = optimise_layout(xy, flat.vertices_3d, faces, flat.edges, l1, lost, alpha,
                                    angle_bound_deg=angle_bound_deg)
        first = first or stats
    scale = min_ratio_scale(xy, flat.edges, l1)
    xy = xy * scale
    # The figures of what is returned, its joints measured anew.
    final = replace(flat, vertices=xy)
    _, room = beam_room(final, beam_width_mm, profile, blocks=False)
    l0, lost = final.flat_length_mm, final.flat_length_mm - room
    ratio = edge_ratio(l0, l1, lost, alpha)
    stats = replace(stats, worst_ratio=float(ratio.max(initial=0.0)), infeasible=int((ratio > 1 + 1e-9).sum()),
                    margin_mm=float(margin_mm(l0, l1, lost, alpha).min(initial=np.inf)))
    stats = replace(stats, conformal_worst_ratio=first.conformal_worst_ratio,
                    conformal_margin_mm=first.conformal_margin_mm,
                    conformal_infeasible=first.conformal_infeasible, time_s=time.perf_counter() - t0,
                    improved=stats.worst_ratio < first.conformal_worst_ratio - 1e-9,
                    conformal_weight=stats.conformal_weight or first.conformal_weight)
    out = replace(flat, vertices=xy)  # scale stays the conformal map's scale-up
    ratio = out.flat_length_mm / l1
    out.info = replace(flat.info, conformal_max_length_ratio=flat.info.max_length_ratio,  # ShrinkageStats
                       max_length_ratio=float(ratio.max()), min_length_ratio=float(ratio.min()),
                       max_shrink_fraction=float(1.0 - 1.0 / ratio.max()),
                       flipped_faces=int((_signed_areas(xy, faces) <= 0).sum()))
    return out, stats
