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
* the end slopes of the centreline relative to the chord, ``-c.n`` at each end (bending that
  moves the beam along its height: out of the surface) and ``-c.b`` (along its width: in the
  surface's plane);
* twist ``(b_i.n_j - n_i.b_j) / 2``, the relative rotation of the two end sections about the axis.

The energy is the linear beam's, ``1/2 EA/L e^2 + EI/L (2 s_i^2 + 2 s_i s_j + 2 s_j^2)`` per
bending plane ``+ 1/2 GJ/L psi^2`` (Hermite cubic), on these strains less their rest values --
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
        self.k_bend_n = np.asarray(k_bend_n, dtype=float)  # EI / L0 for bending along n (out of plane)
        self.k_bend_b = np.asarray(k_bend_b, dtype=float)  # EI / L0 for bending along b (in plane)
        self.k_twist = np.asarray(k_twist, dtype=float)  # GJ / L0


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
    raw = np.stack([L, -_dot(c, nA), -_dot(c, nB), -_dot(c, bA), -_dot(c, bB),
                    0.5 * (_dot(bA, nB) - _dot(nA, bB))], axis=1)
    return d, L, c, (nA, nB, bA, bB), raw


def _stress(el: ElementData, r: np.ndarray) -> np.ndarray:
    """K r per element: the generalised stresses conjugate to the strain deviations r (m, 6)."""
    s = np.empty_like(r)
    s[:, 0] = el.k_axial * r[:, 0]
    s[:, 1] = el.k_bend_n * (4 * r[:, 1] + 2 * r[:, 2])
    s[:, 2] = el.k_bend_n * (2 * r[:, 1] + 4 * r[:, 2])
    s[:, 3] = el.k_bend_b * (4 * r[:, 3] + 2 * r[:, 4])
    s[:, 4] = el.k_bend_b * (2 * r[:, 3] + 4 * r[:, 4])
    s[:, 5] = el.k_twist * r[:, 5]
    return s


def energy(el: ElementData, x, R, rest) -> np.ndarray:
    """Strain energy per element; ``rest`` is the (m, 6) rest value of each raw strain."""
    *_, raw = strains(el, x, R)
    r = raw - rest
    return 0.5 * np.einsum("mi,mi->m", r, _stress(el, r))


def gradient_hessian(el: ElementData, x, R, rest):
    """Per element: energy (m,), gradient (m, 12) and Hessian (m, 12, 12)."""
    d, L, c, (nA, nB, bA, bB), raw = strains(el, x, R)
    m = len(L)
    r = raw - rest
    s = _stress(el, r)
    e = 0.5 * np.einsum("mi,mi->m", r, s)
    P = _I3 - _outer(c, c)  # projector normal to the chord
    invL = (1.0 / L)[:, None, None]
    J = np.zeros((m, 6, 12))
    H = np.zeros((m, 12, 12))
    ui, ti, uj, tj = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12)

    # stretch: dL/dd = c, d2L/dd2 = P / L
    J[:, 0, ui], J[:, 0, uj] = -c, c
    _add_dd(H, s[:, 0, None, None] * P * invL)

    # slopes: strain = -(c . a) with a a director of end A (node i) or B (node j)
    for row, a, t in ((1, nA, ti), (2, nB, tj), (3, bA, ti), (4, bB, tj)):
        ca = _dot(c, a)
        gd = (a - ca[:, None] * c) / L[:, None]
        J[:, row, ui], J[:, row, uj], J[:, row, t] = gd, -gd, -np.cross(a, c)
        w = -s[:, row]  # the strain is minus f = c . a
        wn = w[:, None, None]
        hdd = (-(_outer(a, c) + _outer(c, a)) - ca[:, None, None] * (_I3 - 3 * _outer(c, c))) * invL**2
        _add_dd(H, wn * hdd)
        htd = wn * (skew(a) @ P) * invL  # d2f / dtheta dd
        H[:, t, uj] += htd
        H[:, t, ui] -= htd
        H[:, uj, t] += np.swapaxes(htd, 1, 2)
        H[:, ui, t] -= np.swapaxes(htd, 1, 2)
        H[:, t, t] += wn * (0.5 * (_outer(c, a) + _outer(a, c)) - ca[:, None, None] * _I3)

    # twist: (bA . nB - nA . bB) / 2
    for a, b, sign in ((bA, nB, 0.5), (nA, bB, -0.5)):
        J[:, 5, ti] += sign * np.cross(a, b)
        J[:, 5, tj] += sign * np.cross(b, a)
        wn = (sign * s[:, 5])[:, None, None]
        same = 0.5 * (_outer(a, b) + _outer(b, a)) - _dot(a, b)[:, None, None] * _I3
        H[:, ti, ti] += wn * same
        H[:, tj, tj] += wn * same
        cross = -skew(a) @ skew(b)
        H[:, ti, tj] += wn * cross
        H[:, tj, ti] += wn * np.swapaxes(cross, 1, 2)

    g = np.einsum("mai,ma->mi", J, s)
    KJ = np.empty_like(J)
    for row in range(6):
        KJ[:, row] = _stress_rows(el, J, row)
    H += np.matmul(J.transpose(0, 2, 1), KJ)
    return e, g, H


def _stress_rows(el: ElementData, J, row):
    """Row ``row`` of K J, K the block-diagonal element stiffness of the strains."""
    if row == 0:
        return el.k_axial[:, None] * J[:, 0]
    if row == 5:
        return el.k_twist[:, None] * J[:, 5]
    k = el.k_bend_n if row in (1, 2) else el.k_bend_b
    first = 1 if row in (1, 2) else 3
    mine, other = row, (first + 1 if row == first else first)
    return k[:, None] * (4 * J[:, mine] + 2 * J[:, other])


def _add_dd(H, hdd):
    """Add a block that depends on d = x_j - x_i only."""
    H[:, 0:3, 0:3] += hdd
    H[:, 6:9, 6:9] += hdd
    H[:, 0:3, 6:9] -= hdd
    H[:, 6:9, 0:3] -= hdd
