"""Even-odd scanline fill of many polygons at once (the raster rows of :mod:`fourdmesh.fabrication.toolpath`).

A job is a set of rings (a polygon with holes) in the pattern frame, the rotation into its
raster frame, a row spacing and whether it is solid. :func:`scan_segments` returns every
job's raster segments in serpentine order, the jobs batched into padded numpy arrays so a
whole pattern costs a few array operations rather than a dozen per block.
"""

from __future__ import annotations

import math

import numpy as np

# Padded cells per batch of scan_segments (rows x edges x jobs): big enough that numpy's
# per-call cost vanishes, small enough that a few long blocks do not pad every other one.
SCAN_CELLS = 1 << 18


def scan_segments(jobs: list[tuple], min_segment_mm: float) -> list[np.ndarray]:
    """Per job (rings, to_frame, spacing_mm, solid): (m, 2, 2) raster segments [start, end]
    in the raster frame, in serpentine order.

    An even-odd scanline over every ring's edges, all rows at once: exact for any polygon
    with holes. Jobs are batched (padded with edges and rows that never cross), so a whole
    pattern costs a few numpy operations. Rows go bottom to top; every other row runs
    right to left.
    """
    if not jobs:
        return []
    # Every ring of every job in one array: edge k runs from point k to the next of its ring.
    frame = [ring @ to_frame.T for rings, to_frame, _, _ in jobs for ring in rings]
    sizes = np.array([len(f) for f in frame])
    first = np.repeat(np.cumsum(sizes) - sizes, sizes)
    pts = np.concatenate(frame)
    nxt = first + (np.arange(len(pts)) - first + 1) % np.repeat(sizes, sizes)
    e_all = np.concatenate([pts, pts[nxt]], axis=1)
    per_job = np.add.reduceat(sizes, np.cumsum([0] + [len(job[0]) for job in jobs[:-1]]))
    starts = np.cumsum(per_job) - per_job
    job = np.repeat(np.arange(len(jobs)), per_job)
    x1, y1, x2, y2 = e_all.T
    y_lo = np.minimum.reduceat(np.minimum(y1, y2), starts)
    y_hi = np.maximum.reduceat(np.maximum(y1, y2), starts)
    tol = 1e-6 * np.maximum(1.0, y_hi - y_lo)
    level = (np.abs(y1 - y2) <= tol[job]) & (np.abs(x1 - x2) > tol[job])
    flat_lo = np.logical_or.reduceat(level & (np.abs(y1 - y_lo[job]) <= tol[job]), starts)
    flat_hi = np.logical_or.reduceat(level & (np.abs(y1 - y_hi[job]) <= tol[job]), starts)
    edges = np.split(e_all, starts[1:])
    rows = [row_positions(lo, hi, spacing_mm, solid, flat_lo=f_lo, flat_hi=f_hi)
            for (_, _, spacing_mm, solid), lo, hi, f_lo, f_hi
            in zip(jobs, y_lo.tolist(), y_hi.tolist(), flat_lo.tolist(), flat_hi.tolist())]
    out: list[np.ndarray] = [np.empty((0, 2, 2))] * len(jobs)
    order = sorted(range(len(jobs)), key=lambda n: (len(rows[n]), len(edges[n])))
    start = 0
    while start < len(order):
        stop, n_edges = start + 1, len(edges[order[start]])
        while stop < len(order):
            e_next = max(n_edges, len(edges[order[stop]]))
            if (stop + 1 - start) * len(rows[order[stop]]) * e_next > SCAN_CELLS:
                break
            stop, n_edges = stop + 1, e_next
        batch = order[start:stop]
        for n, segs in zip(batch, _scan_batch([edges[n] for n in batch], [rows[n] for n in batch], min_segment_mm)):
            out[n] = segs
        start = stop
    return out


def _scan_batch(edges: list[np.ndarray], rows: list[np.ndarray], min_segment_mm: float) -> list[np.ndarray]:
    k_n, e_n, r_n = len(edges), max(len(e) for e in edges), max(len(r) for r in rows)
    pad = np.zeros((k_n, e_n, 4))
    pad[:, :, 1] = pad[:, :, 3] = np.inf  # padding edges lie at y = inf: never crossed
    ys = np.full((k_n, r_n), np.nan)  # padding rows cross nothing
    for k, (e, r) in enumerate(zip(edges, rows)):
        pad[k, :len(e)], ys[k, :len(r)] = e, r
    x1, y1, x2, y2 = (pad[:, :, c][:, None, :] for c in range(4))
    y = ys[:, :, None]
    lo, hi = np.minimum(y1, y2), np.maximum(y1, y2)
    with np.errstate(invalid="ignore"):  # padding: inf - inf, nan rows
        hit = (lo <= y) & (y < hi)
        dy = np.where(y2 != y1, y2 - y1, 1.0)  # level edges never hit (half-open test above)
        t = (y - y1) / dy
        xs = np.sort(np.where(hit, x1 + t * (x2 - x1), np.inf), axis=2)
    counts = hit.sum(axis=2)
    n_pairs = int(counts.max(initial=0)) // 2
    if n_pairs == 0:
        return [np.empty((0, 2, 2)) for _ in edges]
    xa, xb = xs[:, :, 0:2 * n_pairs:2], xs[:, :, 1:2 * n_pairs:2]  # (jobs, rows, pairs)
    with np.errstate(invalid="ignore"):  # inf - inf where a row has fewer crossings
        valid = (np.arange(n_pairs) * 2 + 1 < counts[:, :, None]) & (xb - xa >= min_segment_mm)
    rank = np.cumsum(valid.any(axis=2), axis=1) - 1  # serpentine parity counts only rows that print
    k, r, j = np.nonzero(valid)
    odd = (rank[k, r] % 2).astype(bool)
    order = np.lexsort((np.where(odd, -j, j), r, k))  # odd rows: right to left
    k, r, j, odd = k[order], r[order], j[order], odd[order]
    a, b, yy = xa[k, r, j], xb[k, r, j], ys[k, r]
    start_x, end_x = np.where(odd, b, a), np.where(odd, a, b)
    segs = np.stack([np.stack([start_x, yy], axis=1), np.stack([end_x, yy], axis=1)], axis=1)
    return np.split(segs, np.cumsum(np.bincount(k, minlength=k_n))[:-1])


def row_positions(y_lo: float, y_hi: float, spacing_mm: float, solid: bool, *,
                   flat_lo: bool = True, flat_hi: bool = True) -> np.ndarray:
    """Where the raster rows go across [y_lo, y_hi].

    Solid: spread evenly from edge to edge, as close to ``spacing_mm`` apart as fits, so
    the beads reach the outline on both sides (the end rows sit a hair inside, never on an
    edge, where the even-odd rule is ambiguous). Where the region ends in a corner rather
    than an edge along the rows (``flat_lo``/``flat_hi`` False: a tapered block), a row at
    the extreme would only touch the tip and be dropped, leaving a bare wedge; the end row
    goes half a spacing in instead, so its bead reaches the tip. Sparse: exactly
    ``spacing_mm`` apart, centred -- end rows at the extremes would only graze corners.
    """
    eps = 1e-6
    if solid and math.isfinite(spacing_mm):
        inner_lo = y_lo + (0.0 if flat_lo else spacing_mm / 2)
        inner_hi = y_hi - (0.0 if flat_hi else spacing_mm / 2)
        if inner_hi - inner_lo > 2 * eps:
            y_lo, y_hi = inner_lo, inner_hi
    span = y_hi - y_lo - 2 * eps
    mid = (y_lo + y_hi) / 2
    if span <= 0 or not math.isfinite(spacing_mm):
        return np.array([mid])
    if solid:
        n = max(1, int(round(span / spacing_mm)) + 1)
        return np.array([mid]) if n == 1 else np.linspace(y_lo + eps, y_hi - eps, n)
    n = int(span / spacing_mm + 1e-9) + 1
    return mid + (np.arange(n) - (n - 1) / 2) * spacing_mm
