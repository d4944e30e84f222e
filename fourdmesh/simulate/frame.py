"""The load test: a linear 3D space frame of Euler-Bernoulli beams, 6 DOF per node.

The paper's "Structural Simulation" models the wireframe with space frame elements, each with
two end nodes (position and angles) and a rectangular cross-section; PLA at E = 3.5 GPa and
nu = 0.36. The element stiffness is the textbook 12 x 12 matrix (McGuire, Gallagher &
Ziemian, "Matrix Structural Analysis", 2nd ed., eq. 4.34) in element axes -- x along the beam,
z along the section's height (``up``, the surface normal), y = z x x across its width -- turned
into global axes. Supports fix all six DOF of their nodes (or the DOF a test names); loads are
nodal forces.

The stress reported per element is the largest normal stress at its ends, where the moments
of an unloaded span peak: ``|N| / A + |M_y| / S_y + |M_z| / S_z`` (axial plus both bendings,
section moduli ``S = I / (half depth)``); shear and torsion stresses are left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from scipy.sparse.linalg import splu, spsolve

from ..errors import UserError
from .model import section


@dataclass
class FrameModel:
    nodes: np.ndarray  # (n, 3) mm
    elements: np.ndarray  # (m, 2)
    width_mm: np.ndarray  # (m,)
    height_mm: np.ndarray  # (m,)
    up: np.ndarray  # (m, 3) unit vector of the section's height
    e_mpa: float
    nu: float
    supports: np.ndarray  # (k,) node indices, all DOF fixed
    load_nodes: np.ndarray  # (j,)
    load_forces_n: np.ndarray  # (j, 3)
    support_dofs: np.ndarray | None = None  # (k, 6) bool: which DOF each support fixes (None: all)


@dataclass
class FrameResult:
    displacements: np.ndarray  # (n, 6): mm and rad
    end_forces: np.ndarray  # (m, 12) element-axis forces (N) and moments (N mm) at both ends
    stress_mpa: np.ndarray  # (m,)
    max_displacement_mm: float
    max_displacement_node: int
    max_stress_mpa: float
    max_stress_element: int
    time_s: float = 0.0


def local_axes(p0: np.ndarray, p1: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(m, 3, 3) rows x (along), y (width), z (height) of each element."""
    x = p1 - p0
    x /= np.linalg.norm(x, axis=1)[:, None]
    z = up - np.einsum("ij,ij->i", up, x)[:, None] * x
    norm = np.linalg.norm(z, axis=1)
    bad = norm < 1e-9  # up along the beam: any perpendicular will do
    if bad.any():
        alt = np.where(np.abs(x[bad, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
        z[bad] = alt - np.einsum("ij,ij->i", alt, x[bad])[:, None] * x[bad]
        norm[bad] = np.linalg.norm(z[bad], axis=1)
    z /= norm[:, None]
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def local_stiffness(L, E, G, A, Iy, Iz, J) -> np.ndarray:
    """(m, 12, 12) element stiffness in element axes; Iy resists bending in xz, Iz in xy."""
    m = len(L)
    k = np.zeros((m, 12, 12))
    ea, gj = E * A / L, G * J / L
    k[:, 0, 0] = k[:, 6, 6] = ea
    k[:, 0, 6] = k[:, 6, 0] = -ea
    k[:, 3, 3] = k[:, 9, 9] = gj
    k[:, 3, 9] = k[:, 9, 3] = -gj
    for I, (v1, r1, v2, r2), s in ((Iz, (1, 5, 7, 11), 1.0), (Iy, (2, 4, 8, 10), -1.0)):
        a, b, c = 12 * E * I / L**3, 6 * E * I / L**2, E * I / L
        # s = -1 in the xz plane: a positive rotation about y lifts -z (right-hand rule).
        entries = {(v1, v1): a, (v2, v2): a, (v1, v2): -a,
                   (v1, r1): s * b, (v1, r2): s * b, (v2, r1): -s * b, (v2, r2): -s * b,
                   (r1, r1): 4 * c, (r2, r2): 4 * c, (r1, r2): 2 * c}
        for (i, j), val in entries.items():
            k[:, i, j] = val
            k[:, j, i] = val
    return k


def solve_frame(fm: FrameModel) -> FrameResult:
    """Linear static solution of the frame; refuses a frame its supports leave loose."""
    import time

    t0 = time.perf_counter()
    nodes, conn = np.asarray(fm.nodes, float), np.asarray(fm.elements, int)
    n, m = len(nodes), len(conn)
    if len(fm.supports) == 0:
        raise UserError("load test: no supported node; choose --support boundary, corners or lowest")
    p0, p1 = nodes[conn[:, 0]], nodes[conn[:, 1]]
    L = np.linalg.norm(p1 - p0, axis=1)
    if np.any(L <= 1e-9):
        raise UserError("load test: two nodes of a beam coincide in the predicted shape")
    A, Iy, Iz, J = section(fm.width_mm, fm.height_mm)
    G = fm.e_mpa / (2 * (1 + fm.nu))
    lam = local_axes(p0, p1, np.asarray(fm.up, float))
    T = np.zeros((m, 12, 12))
    for b in range(4):
        T[:, 3 * b:3 * b + 3, 3 * b:3 * b + 3] = lam
    kl = local_stiffness(L, fm.e_mpa, G, A, Iy, Iz, J)
    kg = np.einsum("mji,mjk,mkl->mil", T, kl, T)
    dofs = np.concatenate([6 * conn[:, [0]] + np.arange(6), 6 * conn[:, [1]] + np.arange(6)], axis=1)
    rows = np.repeat(dofs[:, :, None], 12, axis=2).ravel()
    cols = np.repeat(dofs[:, None, :], 12, axis=1).ravel()
    K = sp.csr_matrix((kg.ravel(), (rows, cols)), shape=(6 * n, 6 * n))
    f = np.zeros(6 * n)
    for node, force in zip(fm.load_nodes, fm.load_forces_n):
        f[6 * int(node):6 * int(node) + 3] += force
    fixed = np.zeros(6 * n, bool)
    mask = np.ones((len(fm.supports), 6), bool) if fm.support_dofs is None else np.asarray(fm.support_dofs, bool)
    for s, which in zip(fm.supports, mask):
        fixed[6 * int(s):6 * int(s) + 6] |= which
    used = np.zeros(n, bool)
    used[conn.ravel()] = True
    for node in np.flatnonzero(~used):  # a node no beam reaches carries nothing
        fixed[6 * node:6 * node + 6] = True
    free = np.flatnonzero(~fixed)
    u = np.zeros(6 * n)
    if len(free):
        Kff = K[free][:, free].tocsc()
        import warnings

        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a singular matrix is reported below, as a mechanism
            try:
                # Symmetric positive definite: a symmetric ordering with diagonal pivots is fastest.
                u[free] = splu(Kff, permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                               options={"SymmetricMode": True}).solve(f[free])
            except RuntimeError:
                u[free] = spsolve(Kff, f[free])
        resid = np.linalg.norm(K[free] @ u - f[free])
        if not np.all(np.isfinite(u)) or resid > 1e-3 * max(np.linalg.norm(f), 1e-12):
            raise UserError("load test: the supports leave part of the frame free to move (a mechanism); "
                            "choose more supports (--support boundary)")
    ue = u[dofs]
    fe = np.einsum("mij,mjk,mk->mi", kl, T, ue)
    Sy = fm.width_mm * fm.height_mm**2 / 6.0
    Sz = fm.height_mm * fm.width_mm**2 / 6.0
    axial = np.abs(fe[:, 0]) / A
    s1 = axial + np.abs(fe[:, 4]) / Sy + np.abs(fe[:, 5]) / Sz
    s2 = axial + np.abs(fe[:, 10]) / Sy + np.abs(fe[:, 11]) / Sz
    stress = np.maximum(s1, s2)
    disp = u.reshape(n, 6)
    dmag = np.linalg.norm(disp[:, :3], axis=1)
    return FrameResult(displacements=disp, end_forces=fe, stress_mpa=stress,
                       max_displacement_mm=float(dmag.max(initial=0.0)), max_displacement_node=int(np.argmax(dmag)),
                       max_stress_mpa=float(stress.max(initial=0.0)),
                       max_stress_element=int(np.argmax(stress)) if m else -1, time_s=time.perf_counter() - t0)
