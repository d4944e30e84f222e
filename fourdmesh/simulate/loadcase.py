"""Where the load test holds the net and where it pushes (the paper's test: four corners, centre)."""

from __future__ import annotations

import math

import numpy as np

from ..errors import UserError

SUPPORTS = ("boundary", "corners", "lowest")
LOAD_AT = ("center", "top", "all")


def boundary_vertices(vertices_2d: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Vertices on the outer face of the flat net (a planar straight-line graph), in order.

    Faces are traced with the rotation system (at each vertex turn to the next beam
    clockwise); the outer face is the one of the largest absolute area.
    """
    v = np.asarray(vertices_2d, float)
    e = np.asarray(edges, int).reshape(-1, 2)
    e = e[e[:, 0] != e[:, 1]]
    if len(e) == 0:
        return np.zeros(0, int)
    org = np.r_[e[:, 0], e[:, 1]]
    dst = np.r_[e[:, 1], e[:, 0]]
    m = len(e)
    twin = np.r_[np.arange(m, 2 * m), np.arange(m)]
    d = v[dst] - v[org]
    ang = np.arctan2(d[:, 1], d[:, 0])
    order = np.lexsort((ang, org))  # outgoing half-edges of each vertex, counter-clockwise
    pos = np.empty(2 * m, int)
    pos[order] = np.arange(2 * m)
    start = np.searchsorted(org[order], np.arange(len(v)))
    count = np.bincount(org, minlength=len(v))
    nxt = np.empty(2 * m, int)
    for h in range(2 * m):
        t = twin[h]
        vtx = org[t]
        k = pos[t] - start[vtx]
        nxt[h] = order[start[vtx] + (k - 1) % count[vtx]]  # the next beam clockwise from the way back
    seen = np.zeros(2 * m, bool)
    best, best_area = None, -1.0
    for h0 in range(2 * m):
        if seen[h0]:
            continue
        face, h = [], h0
        while not seen[h]:
            seen[h] = True
            face.append(h)
            h = nxt[h]
        p = v[org[face]]
        area = 0.5 * abs(float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])))
        if area > best_area:
            best, best_area = face, area
    out = []
    for h in best:
        if org[h] not in out:
            out.append(int(org[h]))
    return np.asarray(out, int)


def choose_supports(how: str, vertices_2d, edges, positions) -> np.ndarray:
    """Vertex indices whose six DOF the load test fixes."""
    if how not in SUPPORTS:
        raise UserError(f"unknown support {how!r}; use one of: {', '.join(SUPPORTS)}")
    pos = np.asarray(positions, float)
    rim = boundary_vertices(vertices_2d, edges)
    if how == "boundary":
        return np.unique(rim)
    if how == "corners":
        # The paper's test holds four corners: the rim vertices furthest out along the diagonals.
        flat = np.asarray(vertices_2d, float)[rim]
        flat = flat - flat.mean(axis=0)
        picks = [rim[int(np.argmax(flat @ np.array(dvec)))]
                 for dvec in ((1, 1), (-1, 1), (-1, -1), (1, -1))]
        return np.unique(picks)
    z = pos[:, 2]
    span = float(np.ptp(z)) if len(z) else 0.0
    low = np.flatnonzero(z <= z.min() + 0.02 * span + 1e-9)
    if len(low) < 3:
        low = np.argsort(z)[:3]
    return np.unique(low)


def choose_loads(at: str, total_n: float, positions, supports) -> tuple[np.ndarray, np.ndarray]:
    """(nodes, forces) of a total force ``total_n`` along -Z."""
    if at not in LOAD_AT:
        raise UserError(f"unknown load position {at!r}; use one of: {', '.join(LOAD_AT)}")
    if not (math.isfinite(total_n) and total_n >= 0):
        raise UserError(f"--load must be a force in N, zero or more (got {total_n})")
    pos = np.asarray(positions, float)
    free = np.setdiff1d(np.arange(len(pos)), supports)
    if len(free) == 0:
        raise UserError("load test: every node is supported; nothing can carry the load")
    if at == "center":
        c = pos[:, :2].mean(axis=0)
        nodes = free[[int(np.argmin(np.linalg.norm(pos[free, :2] - c, axis=1)))]]
    elif at == "top":
        nodes = free[[int(np.argmax(pos[free, 2]))]]
    else:
        nodes = free
    forces = np.zeros((len(nodes), 3))
    forces[:, 2] = -total_n / len(nodes)
    return nodes, forces
