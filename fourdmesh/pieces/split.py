"""Cut a mesh along its edges into pieces that each fit the bed (paper, "Segmentation").

The paper splits parts larger than the printer into pieces "that fit the print bed when
flattened" and joins them after (shrinkage) or before (bending) triggering. Here a piece is
a set of faces; the cut runs along mesh edges, so every edge on a cut belongs to the two
pieces beside it (each prints half of that beam, see :mod:`fourdmesh.pieces.design`).

The partition is a recursive spectral bisection of the dual graph (faces are nodes, the
edges between faces are links). A link's weight is what cutting that edge costs: its
length, times more where the surface bends across it, so the Fiedler vector's level sets
follow short cuts through the flattest parts. Each bisection keeps both sides one
topological disk (the conformal map and the net need one) and as close to the wanted area
share as a cheap cut allows.

Works for triangle and quad faces (the bending method's net) alike. Plain arrays in and out.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np

from ..errors import UserError

# How much more a cut across a bent edge costs than one across a flat edge of the same
# length, per radian of dihedral angle: enough for the cut to detour around a ridge by a
# few edges, not enough to double its length.
CURVATURE_WEIGHT = 4.0

# A bisection may miss its area share by this much (fraction of the region's area) to take
# a shorter cut; forced counts (--pieces) keep closer to an even share.
SHARE_SLACK = 0.2

MAX_PIECES = 16


@dataclass(frozen=True)
class Partition:
    """``labels[f]`` is the piece of face f (0..n-1); ``cut_edges`` the (k, 2) vertex pairs on cuts."""

    labels: np.ndarray
    n_pieces: int
    cut_edges: np.ndarray
    cut_length_mm: float


def face_edges(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undirected edges of a polygon list and, per face side, the edge it is: (edges, side_edge (f, k))."""
    f = np.asarray(faces, dtype=np.int64)
    k = f.shape[1]
    a = f.reshape(-1)
    b = np.roll(f, -1, axis=1).reshape(-1)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    n = int(f.max()) + 1 if f.size else 1
    keys, inv = np.unique(lo * n + hi, return_inverse=True)
    return np.column_stack([keys // n, keys % n]), inv.reshape(len(f), k)


def dual_links(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs of faces sharing an edge, the edge between them, and the cost of cutting it."""
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    edges, side = face_edges(f)
    pairs, e = _face_pairs(side)
    fa, fb = pairs.T
    length = np.linalg.norm(v[edges[e, 1]] - v[edges[e, 0]], axis=1)
    n = face_normals(v, f)
    dihedral = np.arccos(np.clip((n[fa] * n[fb]).sum(axis=1), -1.0, 1.0))
    cost = length * (1.0 + CURVATURE_WEIGHT * dihedral)
    return pairs, e, cost


def face_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    # Newell's normal: right for triangles and for slightly non-planar quads alike.
    p = v[f]
    q = np.roll(p, -1, axis=1)
    n = np.cross(p, q).sum(axis=1)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)


def face_areas(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    p = v[f]
    return 0.5 * np.linalg.norm(np.cross(p, np.roll(p, -1, axis=1)).sum(axis=1), axis=1)


def is_disk(faces: np.ndarray) -> bool:
    """One connected manifold piece with one boundary loop and Euler characteristic 1."""
    f = np.asarray(faces, dtype=np.int64)
    if len(f) == 0:
        return False
    edges, side = face_edges(f)
    count = np.bincount(side.reshape(-1), minlength=len(edges))
    if (count > 2).any():
        return False
    used = np.unique(f)
    if len(used) - len(edges) + len(f) != 1:
        return False
    bnd = edges[count == 1]
    if len(bnd) == 0:
        return False
    deg = np.bincount(bnd.reshape(-1), minlength=int(f.max()) + 1)
    if (deg[deg > 0] != 2).any():  # a pinch: two boundary loops touching at a vertex
        return False
    return _components(len(f), _face_pairs(side)[0]) == 1 and _loop_count(bnd) == 1


def _face_pairs(side: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(k, 2) faces sharing an edge and that edge, from face_edges' ``side`` (face, corner) -> edge."""
    flat = side.reshape(-1)
    order = np.argsort(flat, kind="stable")
    s = flat[order]
    pair = np.flatnonzero(s[1:] == s[:-1])
    n_corners = side.shape[1]
    return np.column_stack([order[pair] // n_corners, order[pair + 1] // n_corners]), s[pair]


def _labels_of(n: int, pairs: np.ndarray) -> np.ndarray:
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    return connected_components(g, directed=False)[1]


def _components(n: int, pairs: np.ndarray) -> int:
    return int(_labels_of(n, pairs).max()) + 1 if n else 0


def _loop_count(bnd: np.ndarray) -> int:
    used, inv = np.unique(bnd, return_inverse=True)
    return _components(len(used), inv.reshape(-1, 2))


# -- bisection ------------------------------------------------------------------------------

def _spectral_vectors(n: int, links: np.ndarray, weight: np.ndarray) -> list[np.ndarray]:
    """Orderings to cut along: the Laplacian's second eigenvector and, as a near-symmetric
    region (a square, a disk) has its second and third eigenvalues (almost) equal and any mix
    of the two is as good, mixes of the second and third at eight angles.

    Links weigh by 1/cost so that cheap edges are cut first.
    """
    import scipy.sparse as sp

    w = 1.0 / np.maximum(weight, 1e-9)
    i, j = links[:, 0], links[:, 1]
    A = sp.coo_matrix((np.r_[w, w], (np.r_[i, j], np.r_[j, i])), shape=(n, n)).tocsr()
    L = sp.diags(np.asarray(A.sum(axis=1)).ravel()) - A
    if n <= 2500:
        _, vecs = np.linalg.eigh(L.toarray())
    else:
        from scipy.sparse.linalg import eigsh

        _, vecs = eigsh(L.tocsc(), k=3, sigma=-1e-6, which="LM")
    if vecs.shape[1] < 3:
        return [vecs[:, 1]]
    return [math.cos(t) * vecs[:, 1] + math.sin(t) * vecs[:, 2] for t in np.arange(8) * math.pi / 8]


def _clean_side(side: np.ndarray, links: np.ndarray, rounds: int = 4) -> np.ndarray:
    """Smooth a ragged cut: a face most of whose neighbours are across moves over; then each side
    keeps only its largest connected part (the rest joins the other side)."""
    side = side.copy()
    n = len(side)
    for _ in range(rounds):
        same = np.zeros(n)
        other = np.zeros(n)
        eq = side[links[:, 0]] == side[links[:, 1]]
        for col in (0, 1):
            np.add.at(same, links[eq, col], 1)
            np.add.at(other, links[~eq, col], 1)
        flip = other > same + 0.5
        if not flip.any():
            break
        side[flip] = ~side[flip]
    for value in (True, False):
        idx = np.flatnonzero(side == value)
        if len(idx) == 0:
            continue
        inside = np.isin(links, idx).all(axis=1)
        remap = -np.ones(n, dtype=np.int64)
        remap[idx] = np.arange(len(idx))
        lab = _labels_of(len(idx), remap[links[inside]])
        keep = np.argmax(np.bincount(lab))
        side[idx[lab != keep]] = not value
    return side


def bisect(faces: np.ndarray, links: np.ndarray, cost: np.ndarray, area: np.ndarray, share: float,
           slack: float = SHARE_SLACK) -> np.ndarray | None:
    """Split faces (a disk) in two disks, side True holding about ``share`` of the area.

    Thresholds on the Fiedler vector within ``slack`` of the share are tried, cheapest cut
    first (cost per unit of the smaller side's area), until both sides are disks.
    """
    n = len(faces)
    if n < 2:
        return None
    r_cost = cost
    candidates = []  # (score, k, order)
    for vec in _spectral_vectors(n, links, cost):
        order = np.argsort(vec, kind="stable")
        rank = np.empty(n, dtype=np.int64)
        rank[order] = np.arange(n)
        cum = np.cumsum(area[order]) / area.sum()  # share of the first k+1 faces
        r = np.sort(rank[links], axis=1)
        diff = np.zeros(n + 1)
        np.add.at(diff, r[:, 0] + 1, r_cost)
        np.add.at(diff, r[:, 1] + 1, -r_cost)
        cut_cost = np.cumsum(diff)[1:n]  # cut after k+1 faces (k = 0..n-2)
        shares = cum[:-1]
        ok = np.flatnonzero(np.abs(shares - share) <= slack)
        if len(ok) == 0:
            ok = np.array([int(np.argmin(np.abs(shares - share)))])
        smaller = np.minimum(shares[ok], 1 - shares[ok])
        score = cut_cost[ok] / np.sqrt(np.maximum(smaller, 1e-9)) * (1 + 2 * np.abs(shares[ok] - share))
        candidates.extend(zip(score.tolist(), ok.tolist(), [order] * len(ok)))
    candidates.sort(key=lambda c: c[0])
    tried = 0
    for _, k, order in candidates:
        side = np.zeros(n, dtype=bool)
        side[order[:k + 1]] = True
        side = _clean_side(side, links)
        if side.all() or not side.any():
            continue
        if is_disk(faces[side]) and is_disk(faces[~side]):
            return side
        tried += 1
        if tried > 60:
            break
    return None


# -- partition ---------------------------------------------------------------------------------

class NoCut(UserError):
    """No cut into pieces that each fit was found (a coarser mesh or other limits may do)."""


Fits = Callable[[np.ndarray], bool]  # face indices -> does that piece fit / is it feasible


def partition(vertices: np.ndarray, faces: np.ndarray, *, pieces: int | None = None,
              fits: Fits | None = None, max_pieces: int | None = None) -> Partition:
    """Cut a disk mesh into ``pieces`` pieces, or into the fewest that each satisfy ``fits``.

    With ``fits``, the counts 1, 2, 3 ... are tried in turn, each as a balanced recursive
    bisection, and the first count whose every piece fits wins (the fewest pieces this way of
    cutting finds). Raises UserError when no count up to ``max_pieces`` works.
    """
    max_pieces = MAX_PIECES if max_pieces is None else max_pieces
    v = np.asarray(vertices, dtype=float)
    f = np.asarray(faces, dtype=np.int64)
    links, link_edge, cost = dual_links(v, f)
    area = face_areas(v, f)
    edges, _ = face_edges(f)
    counts = [pieces] if pieces is not None else range(1, max_pieces + 1)
    if pieces is not None and not 1 <= pieces <= min(max_pieces, len(f)):
        raise UserError(f"--pieces {pieces}: give 1 to {min(max_pieces, len(f))} for this mesh of {len(f)} faces")
    for n in counts:
        labels = _split_into(n, f, links, cost, area, pieces is not None)
        if labels is None:
            if pieces is not None:
                raise NoCut(f"cannot cut this mesh into {pieces} disk-shaped pieces; try another --pieces")
            continue
        if fits is None or all(fits(np.flatnonzero(labels == p)) for p in range(n)):
            cut = labels[links[:, 0]] != labels[links[:, 1]]
            cut_e = edges[link_edge[cut]]
            length = float(np.linalg.norm(v[cut_e[:, 1]] - v[cut_e[:, 0]], axis=1).sum())
            return Partition(labels, n, cut_e, length)
    raise NoCut(f"no way found to cut the surface into at most {max_pieces} pieces that each fit; "
                    "give --pieces N, a larger --max-piece, or a larger printer")


def _split_into(n: int, f, links, cost, area, forced: bool) -> np.ndarray | None:
    """Balanced recursive bisection into n pieces: face -> piece label, or None."""
    labels = np.zeros(len(f), dtype=np.int64)
    regions = [(np.arange(len(f)), n)]
    next_label = 0
    while regions:
        idx, k = regions.pop()
        if k == 1:
            labels[idx] = next_label
            next_label += 1
            continue
        k1 = k // 2
        remap = -np.ones(len(f), dtype=np.int64)
        remap[idx] = np.arange(len(idx))
        inside = (remap[links] >= 0).all(axis=1)
        sub_links = remap[links[inside]]
        side = bisect(f[idx], sub_links, cost[inside], area[idx], k1 / k,
                      slack=SHARE_SLACK / (2 if forced else 1))
        if side is None:
            return None
        regions.append((idx[~side], k - k1))
        regions.append((idx[side], k1))
    return labels


# -- which pieces print an edge ------------------------------------------------------------------

def loose_edges(edges: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Edges of no face (the net's outline stubs)."""
    fe, _ = face_edges(faces)
    n = int(max(edges.max(), faces.max())) + 1
    in_face = np.isin(np.minimum(edges[:, 0], edges[:, 1]) * n + np.maximum(edges[:, 0], edges[:, 1]),
                      fe[:, 0] * n + fe[:, 1])
    return edges[~in_face]


def reach_vertices(vertices: np.ndarray, loose: np.ndarray) -> np.ndarray:
    """The vertices and every vertex the loose edges hanging off them lead to."""
    have = set(vertices.tolist())
    grew = True
    while grew and len(loose):
        grew = False
        for a, b in loose:
            if (a in have) != (b in have):
                have.update((int(a), int(b)))
                grew = True
    return np.fromiter(have, dtype=np.int64)


def edge_pieces(n_vertices: int, faces: np.ndarray, labels: np.ndarray, edges: np.ndarray, n: int) -> np.ndarray:
    """(m, n) bool: which pieces print each edge. An edge of faces belongs to the pieces of its
    faces (two on a cut); an edge of no face (an outline stub of the net) to one piece that holds
    one of its vertices, found by walking out from the faces."""
    m = len(edges)
    out = np.zeros((m, n), dtype=bool)
    key = {int(min(a, b)) * n_vertices + int(max(a, b)): e for e, (a, b) in enumerate(edges)}
    k = faces.shape[1]
    for f, row in enumerate(faces):
        for j in range(k):
            a, b = int(row[j]), int(row[(j + 1) % k])
            e = key.get(min(a, b) * n_vertices + max(a, b))
            if e is not None:
                out[e, labels[f]] = True
    vert = -np.ones(n_vertices, dtype=np.int64)
    for p in range(n - 1, -1, -1):  # the lowest piece wins a shared vertex
        vert[np.unique(faces[labels == p])] = p
    loose = np.flatnonzero(~out.any(axis=1))
    while len(loose):
        progressed = False
        for e in loose:
            a, b = edges[e]
            p = vert[a] if vert[a] >= 0 else vert[b]
            if p >= 0:
                out[e, p] = True
                vert[a] = p if vert[a] < 0 else vert[a]
                vert[b] = p if vert[b] < 0 else vert[b]
                progressed = True
        loose = np.flatnonzero(~out.any(axis=1))
        if not progressed:
            out[loose, 0] = True  # a stub not attached to any face: the first piece prints it
            break
    return out


# -- fit on a bed ------------------------------------------------------------------------------

def fits_rectangle(points: np.ndarray, width_mm: float, height_mm: float, margin_mm: float = 0.0) -> bool:
    """Whether 2D points grown by ``margin_mm`` fit a width x height rectangle at some rotation."""
    return fit_turn(points, width_mm, height_mm, margin_mm) is not None


def fit_turn(points: np.ndarray, width_mm: float, height_mm: float, margin_mm: float = 0.0) -> float | None:
    """The rotation (radians, counter-clockwise) that leaves the points, grown by ``margin_mm``,
    the most room in a width x height rectangle (x along the width); None if none fits.

    Tries the convex hull's edge directions (the smallest box has a side along one) and a
    quarter-degree sweep (the best turn for a given box need not lie along a hull edge).
    """
    from scipy.spatial import ConvexHull, QhullError

    p = np.asarray(points, dtype=float)
    if len(p) == 0:
        return 0.0
    try:
        hull = p[ConvexHull(p).vertices] if len(p) >= 3 else p
    except QhullError:
        hull = p
    d = np.roll(hull, -1, axis=0) - hull
    angles = np.r_[0.0, -np.arctan2(d[:, 1], d[:, 0]), np.arange(0, 1440) * math.pi / 720]
    c, s = np.cos(angles), np.sin(angles)
    x = hull[:, :1] * c - hull[:, 1:2] * s
    y = hull[:, :1] * s + hull[:, 1:2] * c
    w, h = np.ptp(x, axis=0) + 2 * margin_mm, np.ptp(y, axis=0) + 2 * margin_mm
    room = np.minimum(width_mm - w, height_mm - h)
    k = int(np.argmax(room + 1e-9 * (angles == 0)))
    return float(angles[k]) if room[k] >= 0 else None


def turn_points(points: np.ndarray, angle_rad: float) -> np.ndarray:
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.asarray(points, float) @ np.array([[c, s], [-s, c]])


def parse_size(text: str) -> tuple[float, float]:
    """``"300x200"`` (mm) -> (300.0, 200.0); one clear line for anything else."""
    parts = str(text).lower().replace("*", "x").split("x")
    try:
        if len(parts) != 2:
            raise ValueError
        w, h = float(parts[0]), float(parts[1])
    except ValueError:
        raise UserError(f"--max-piece {text!r}: give a size in mm as WxH, e.g. 300x200") from None
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        raise UserError(f"--max-piece {text!r}: both sides must be positive numbers of mm")
    return w, h
