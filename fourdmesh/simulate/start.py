"""A start for Newton on the target itself: the net laid on the surface it was designed for."""

from __future__ import annotations

import numpy as np

from .model import RodModel
from .newton import State, clamp_node
from .rods import energy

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

