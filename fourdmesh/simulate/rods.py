"""Energy, gradient and exact Hessian of corotational rod elements with nodal frames.

Formulation (the one the morph prediction solves): every node carries a position ``x`` and
an orthonormal frame ``R`` (6 DOF: translation and a rotation increment ``theta``, applied as
``R <- exp([theta]) R`` -- the spatial exponential-map update of geometrically exact beams,
Simo & Vu-Quoc 1986). An element joining nodes i and j is a straight Euler-Bernoulli beam in
its *corotated chord frame* (Crisfield, "Non-linear Finite Element Analysis of Solids and
Structures", vol. 2, ch. 17; Battini & Pacoste 2002): its chord ``c = (x_j - x_i) / L``, and
at each end a section director ``n`` (the beam's height direction) and ``b`` (its width
direction), fixed in the node's frame. The six element strains are

* stretch ``L - L_rest``;
* the end slopes of the centreline relative to the chord, the angle ``atan2(-c.n, c.t)`` at each
  end (bending that moves the beam along its height: out of the surface) and ``atan2(-c.b, c.t)``
  (along its width: in the surface's plane), ``t = n x b`` the end's tangent;
* twist ``atan2(b_i.n_j - n_i.b_j, n_i.n_j + b_i.b_j)``, the relative rotation of the two end
  sections about the axis (the twist of the swing-twist split of their relative rotation).

The energy is the linear beam's, ``1/2 EA/L e^2 + 1/2 [s_i s_j] K [s_i s_j]^T`` per bending
plane ``+ 1/2 GJ/L psi^2``, on these strains less their rest values. ``K`` is the end-rotation
stiffness of the beam between the ends: ``EI/L [[4, 2], [2, 4]]`` for a uniform one (Hermite
cubic), and for a stepped one (a porous joint zone, a passive block and half an actuator in
one element) the inverse of its flexibility ``int [(1-x)^2, -x(1-x); -x(1-x), x^2] L dx / EI(x)``
-- exact for a beam loaded at its ends, so a soft zone stays where it is printed --
a rest curvature (bending actuator) is a pair of rest slopes, a shrinkage a rest length. It is
objective (all strains are dot products of vectors that turn together) and exact for rigid
motions of any size; each element must only stay moderately bent, which the subdivision of the
beams ensures. The Hessian below is the exact second derivative of this energy in the
exponential-map coordinates (not the usual approximate corotational tangent), so Newton
converges quadratically.

Local DOF order of an element: ``[u_i (3), theta_i (3), u_j (3), theta_j (3)]``.
"""

from __future__ import annotations

import numpy as np

_I3 = np.eye(3)


def skew(a: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) with ``skew(a) @ x == cross(a, x)``."""
    m = np.zeros(a.shape[:-1] + (3, 3))
    m[..., 0, 1], m[..., 0, 2] = -a[..., 2], a[..., 1]
    m[..., 1, 0], m[..., 1, 2] = a[..., 2], -a[..., 0]
    m[..., 2, 0], m[..., 2, 1] = -a[..., 1], a[..., 0]
    return m


def rotvec_to_matrix(theta: np.ndarray) -> np.ndarray:
    """Rodrigues: (k, 3) rotation vectors -> (k, 3, 3) matrices."""
    ang = np.linalg.norm(theta, axis=1)
    small = ang < 1e-8
    safe = np.where(small, 1.0, ang)
    a = np.where(small, 1.0 - ang**2 / 6.0, np.sin(ang) / safe)
    b = np.where(small, 0.5 - ang**2 / 24.0, (1.0 - np.cos(ang)) / safe**2)
    k = skew(theta)
    return _I3 + a[:, None, None] * k + b[:, None, None] * (k @ k)


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """(k, 3, 3) rotations (angles below pi) -> (k, 3) rotation vectors."""
    w = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(cos)
    s = np.sin(ang)
    factor = np.where(s > 1e-8, ang / np.where(s > 1e-8, 2 * s, 1.0), 0.5)
    return w * factor[:, None]


def _outer(a, b):
    return a[:, :, None] * b[:, None, :]


def _dot(a, b):
    return np.einsum("ij,ij->i", a, b)


class ElementData:
    """Per-element constants: connectivity, section directors in the node frames, stiffnesses."""

    def __init__(self, conn, n_loc, b_loc, k_axial, k_bend_n, k_bend_b, k_twist):
        self.conn = np.asarray(conn, dtype=np.int64)  # (m, 2)
        self.n_loc = np.asarray(n_loc, dtype=float)  # (m, 2, 3): height director per end, node frame
        self.b_loc = np.asarray(b_loc, dtype=float)  # (m, 2, 3): width director per end
        self.k_axial = np.asarray(k_axial, dtype=float)  # EA / L0
        # End-rotation stiffness per bending plane, (m, 3): K11, K12, K22 (see the module's text);
        # a (m,) array is EI / L0 of a uniform beam.
        self.k_bend_n = _end_stiffness(k_bend_n)  # bending along n (out of plane)
        self.k_bend_b = _end_stiffness(k_bend_b)  # bending along b (in plane)
        self.k_twist = np.asarray(k_twist, dtype=float)  # GJ / L0


def _end_stiffness(k) -> np.ndarray:
    k = np.asarray(k, dtype=float)
    if k.ndim == 1:
        return np.column_stack([4 * k, 2 * k, 4 * k])
    return k.reshape(-1, 3)


def strains(el: ElementData, x: np.ndarray, R: np.ndarray):
    """Geometry of the current state: chord, length, world directors and the six raw strains."""
    i, j = el.conn[:, 0], el.conn[:, 1]
    d = x[j] - x[i]
    L = np.sqrt(_dot(d, d))
    c = d / L[:, None]
    nA = np.einsum("mab,mb->ma", R[i], el.n_loc[:, 0])
    nB = np.einsum("mab,mb->ma", R[j], el.n_loc[:, 1])
    bA = np.einsum("mab,mb->ma", R[i], el.b_loc[:, 0])
    bB = np.einsum("mab,mb->ma", R[j], el.b_loc[:, 1])
    tA, tB = np.cross(nA, bA), np.cross(nB, bB)
    ctA, ctB = _dot(c, tA), _dot(c, tB)
    raw = np.stack([L, np.arctan2(-_dot(c, nA), ctA), np.arctan2(-_dot(c, nB), ctB),
                    np.arctan2(-_dot(c, bA), ctA), np.arctan2(-_dot(c, bB), ctB),
                    np.arctan2(_dot(bA, nB) - _dot(nA, bB), _dot(nA, nB) + _dot(bA, bB))], axis=1)
    return d, L, c, (nA, nB, bA, bB, tA, tB), raw


def _stress(el: ElementData, r: np.ndarray) -> np.ndarray:
    """K r per element: the generalised stresses conjugate to the strain deviations r (m, 6)."""
    s = np.empty_like(r)
    s[:, 0] = el.k_axial * r[:, 0]
    kn, kb = el.k_bend_n, el.k_bend_b
    s[:, 1] = kn[:, 0] * r[:, 1] + kn[:, 1] * r[:, 2]
    s[:, 2] = kn[:, 1] * r[:, 1] + kn[:, 2] * r[:, 2]
    s[:, 3] = kb[:, 0] * r[:, 3] + kb[:, 1] * r[:, 4]
    s[:, 4] = kb[:, 1] * r[:, 3] + kb[:, 2] * r[:, 4]
    s[:, 5] = el.k_twist * r[:, 5]
    return s


def energy(el: ElementData, x, R, rest) -> np.ndarray:
    """Strain energy per element; ``rest`` is the (m, 6) rest value of each raw strain."""
    *_, raw = strains(el, x, R)
    r = raw - rest
    return 0.5 * np.einsum("mi,mi->m", r, _stress(el, r))


def gradient_hessian(el: ElementData, x, R, rest):
    """Per element: energy (m,), gradient (m, 12) and Hessian (m, 12, 12)."""
    d, L, c, (nA, nB, bA, bB, tA, tB), raw = strains(el, x, R)
    m = len(L)
    r = raw - rest
    s = _stress(el, r)
    e = 0.5 * np.einsum("mi,mi->m", r, s)
    P = _I3 - _outer(c, c)  # projector normal to the chord
    invL = (1.0 / L)[:, None, None]
    J = np.zeros((m, 6, 12))
    H = np.zeros((m, 12, 12))
    ui, uj = slice(0, 3), slice(6, 9)

    # stretch: dL/dd = c, d2L/dd2 = P / L
    J[:, 0, ui], J[:, 0, uj] = -c, c
    _add_dd(H, s[:, 0, None, None] * P * invL)

    # slopes: the angle of the chord from the end's tangent t, towards -a (a = n or b):
    # psi = atan2(S, C), S = -(c . a), C = c . t -- exact at any size, no false zero with the
    # chord turned back. Its Hessian, weighted by the row's stress sigma, is
    #   sigma (C H_S - S H_C) / rho^2 - sigma sym(2 grad psi (S grad S + C grad C)^T / rho^2);
    # the first part is the Hessian of c . u with u = -sigma (C a + S t) / rho^2 (c . a is linear
    # in a), so one such Hessian per end carries all four slope rows.
    u_end = [np.zeros((m, 3)), np.zeros((m, 3))]
    G, V = np.zeros((m, 12, 4)), np.zeros((m, 12, 4))
    for k, (row, a, t_dir, end) in enumerate(((1, nA, tA, 0), (2, nB, tB, 1), (3, bA, tA, 0), (4, bB, tB, 1))):
        S, gS = _chord_dot_grad(c, L, a, end)
        C, gC = _chord_dot_grad(c, L, t_dir, end)
        S, gS = -S, -gS
        rho2 = np.maximum(S**2 + C**2, 1e-300)
        gpsi = (C[:, None] * gS - S[:, None] * gC) / rho2[:, None]
        J[:, row] = gpsi
        sig = s[:, row]
        u_end[end] -= (sig / rho2)[:, None] * (C[:, None] * a + S[:, None] * t_dir)
        G[:, :, k] = gpsi
        V[:, :, k] = -(sig / rho2)[:, None] * (S[:, None] * gS + C[:, None] * gC)
    GV = np.matmul(G, V.transpose(0, 2, 1))
    H += GV + GV.transpose(0, 2, 1)
    for end in (0, 1):
        _chord_dot_hessian(c, L, P, u_end[end], end, out=H)

    # twist: psi = atan2(S, C), S = bA.nB - nA.bB, C = nA.nB + bA.bB -- the twist angle of the
    # swing-twist split of the relative rotation of the two ends (exact at any size, no false zero
    # at half a turn).
    _, gpsi, hpsi = _atan2(_pair_terms(((bA, nB, 1.0), (nA, bB, -1.0))),
                           _pair_terms(((nA, nB, 1.0), (bA, bB, 1.0))))
    J[:, 5, 3:6], J[:, 5, 9:12] = gpsi[:, :3], gpsi[:, 3:]
    rot = np.r_[3:6, 9:12]
    H[:, rot[:, None], rot[None, :]] += s[:, 5, None, None] * hpsi

    g = np.einsum("mai,ma->mi", J, s)
    KJ = np.empty_like(J)
    for row in range(6):
        KJ[:, row] = _stress_rows(el, J, row)
    H += np.matmul(J.transpose(0, 2, 1), KJ)
    return e, g, H


def _outer6(a, b):
    return a[:, :, None] * b[:, None, :]


def _atan2(S, C):
    """Value, gradient and Hessian of atan2(S, C) from those of S and C (any number of DOF)."""
    Sv, Sg, Sh = S
    Cv, Cg, Ch = C
    rho2 = np.maximum(Sv**2 + Cv**2, 1e-300)  # zero only with the two directions tail to tail
    g = (Cv[:, None] * Sg - Sv[:, None] * Cg) / rho2[:, None]
    r3 = rho2[:, None, None]
    h = ((Cv[:, None, None] * Sh - Sv[:, None, None] * Ch) / r3
         + (_outer6(Sg, Cg) - _outer6(Cg, Sg)) / r3
         - 2 * _outer6(g, Sv[:, None] * Sg + Cv[:, None] * Cg) / r3)
    return np.arctan2(Sv, Cv), g, 0.5 * (h + np.swapaxes(h, 1, 2))


def _chord_dot_grad(c, L, a, end):
    """Value and gradient (m, 12) of c . a, a a director of element end ``end``."""
    ca = _dot(c, a)
    g = np.zeros((len(L), 12))
    gd = (a - ca[:, None] * c) / L[:, None]
    g[:, 0:3], g[:, 6:9] = -gd, gd
    g[:, (3 if end == 0 else 9):(6 if end == 0 else 12)] = np.cross(a, c)
    return ca, g


def _chord_dot_hessian(c, L, P, a, end, out=None):
    """Hessian (m, 12, 12) of c . a, a a (not necessarily unit) director of element end ``end``
    (added into ``out`` when given)."""
    m = len(L)
    ca = _dot(c, a)
    t = slice(3, 6) if end == 0 else slice(9, 12)
    ui, uj = slice(0, 3), slice(6, 9)
    h = np.zeros((m, 12, 12)) if out is None else out
    invL = (1.0 / L)[:, None, None]
    _add_dd(h, (-(_outer(a, c) + _outer(c, a)) - ca[:, None, None] * (_I3 - 3 * _outer(c, c))) * invL**2)
    htd = (skew(a) @ P) * invL  # d2f / dtheta dd
    h[:, t, uj] += htd
    h[:, t, ui] -= htd
    h[:, uj, t] += np.swapaxes(htd, 1, 2)
    h[:, ui, t] -= np.swapaxes(htd, 1, 2)
    h[:, t, t] += 0.5 * (_outer(c, a) + _outer(a, c)) - ca[:, None, None] * _I3
    return h


def _pair_terms(terms):
    """Value, gradient (m, 6) and Hessian (m, 6, 6) in (theta_i, theta_j) of sum w * (a_i . b_j)."""
    m = len(terms[0][0])
    val, g, h = np.zeros(m), np.zeros((m, 6)), np.zeros((m, 6, 6))
    for a, b, w in terms:
        val += w * _dot(a, b)
        g[:, :3] += w * np.cross(a, b)
        g[:, 3:] += w * np.cross(b, a)
        same = 0.5 * (_outer(a, b) + _outer(b, a)) - _dot(a, b)[:, None, None] * _I3
        h[:, :3, :3] += w * same
        h[:, 3:, 3:] += w * same
        cross = -skew(a) @ skew(b)
        h[:, :3, 3:] += w * cross
        h[:, 3:, :3] += w * np.swapaxes(cross, 1, 2)
    return val, g, h


def _stress_rows(el: ElementData, J, row):
    """Row ``row`` of K J, K the block-diagonal element stiffness of the strains."""
    if row == 0:
        return el.k_axial[:, None] * J[:, 0]
    if row == 5:
        return el.k_twist[:, None] * J[:, 5]
    k = el.k_bend_n if row in (1, 2) else el.k_bend_b
    first = 1 if row in (1, 2) else 3
    if row == first:
        return k[:, 0, None] * J[:, first] + k[:, 1, None] * J[:, first + 1]
    return k[:, 1, None] * J[:, first] + k[:, 2, None] * J[:, first + 1]


def _add_dd(H, hdd):
    """Add a block that depends on d = x_j - x_i only."""
    H[:, 0:3, 0:3] += hdd
    H[:, 6:9, 6:9] += hdd
    H[:, 0:3, 6:9] -= hdd
    H[:, 6:9, 0:3] -= hdd
