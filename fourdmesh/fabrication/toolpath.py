"""Blocks -> per-layer raster paths (paper, "Printing path and G-code generation").

Each :class:`~fourdmesh.pattern.model.Block` is filled with straight raster lines in its own
direction (``raster_angle_rad``) at a spacing of ``line_width / density``: solid blocks
touch line to line, joints and porous beams leave a gap as wide as a line (50 % infill)
and turn their raster by 90 degrees every other layer so the layers form a grid.

Line centres stay half a line width inside the pattern's outer edge, so the printed bead
ends on the outline; across an interface with a neighbouring block they run on so that
the two blocks' beads overlap by ``process.block_overlap_mm`` and fuse (the paper's
"slightly overlapping toolpaths at the interface").

Inside a block the lines are joined boustrophedon-wise by short links along the edge;
blocks are visited nearest-neighbour first, each enterable at any corner of its
serpentine (each step one array operation over the entry points left). A block is rastered once per distinct
(neighbour set, raster angle) and the result reused on every layer it spans -- all of a
pattern's rasters in one batch of array operations (:mod:`fourdmesh.fabrication.scanline` for the
rows), not a dozen small calls per block; layers with
the same blocks reuse the same tour, run forwards or backwards, whichever starts nearer
where the previous layer ended. Layers share ToolPath objects: treat them as read-only.

Convex blocks whose corners each touch the outline are inset edge by edge (exact, no
buffering); the others (joints where two beams touch, concave outlines) go through
shapely: (block grown by half the overlap, clipped to block + neighbours), inset by half
a line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import shapely

from ..errors import UserError
from ..pattern.model import Block, Layer, Pattern, ToolPath, Toolpaths
from .scanline import scan_segments

# Touching blocks are found and fused with this tolerance (mm): outlines built from the
# same floats share edges up to round-off, and a hairline crack left in the union would
# open into a line-wide gap once the union is inset.
_TOUCH_MM = 1e-3
# Raster segments shorter than this are dropped: they are the tips of lines that graze a
# corner and would print a blob, not a line.
_MIN_SEGMENT_MM = 0.05


@dataclass(frozen=True)
class _Raster:
    """One block's fill on one kind of layer, in the pattern frame.

    ``variants`` are equivalent ways to print it; each may also be run backwards, so a
    raster can be entered at up to four corners. A convex block's serpentine has a mirror
    image (every row run the other way, links on the other side).
    """

    variants: tuple[tuple[np.ndarray, ...], ...]  # each: polylines (k, 2) printed without lifting

    def ends(self) -> list[tuple[np.ndarray, np.ndarray]]:
        return [(v[0][0], v[-1][-1]) for v in self.variants]

    def lines(self, variant: int, rev: bool) -> tuple[np.ndarray, ...]:
        lines = self.variants[variant]
        return tuple(p[::-1] for p in reversed(lines)) if rev else lines


def _mirrored(polyline: np.ndarray) -> np.ndarray:
    """The serpentine with every row run the other way: swap each row's two ends."""
    return polyline.reshape(-1, 2, 2)[:, ::-1].reshape(-1, 2)


def plan_toolpaths(pattern: Pattern, profile) -> Toolpaths:
    """Raster every block of ``pattern`` and stack the layers (pattern frame, mm)."""
    n_layers = int(pattern.n_layers)
    h = float(pattern.layer_height_mm)
    if n_layers < 1 or not h > 0:
        raise UserError(f"pattern has {n_layers} layers of {h:g} mm; need at least one layer of positive height")
    _check_blocks(pattern.blocks, n_layers)
    width = float(profile.process.line_width_mm)
    planner = _BlockRasterizer(pattern.blocks, width, float(profile.process.block_overlap_mm))
    layers: list[Layer] = []
    orders: dict[tuple, list[tuple[int, int, bool]]] = {}
    built: dict[tuple, list[ToolPath]] = {}
    ends: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}
    here = np.zeros(2)
    # Every raster of every layer at once: a few numpy/GEOS calls over all blocks instead of
    # a dozen small ones per block.
    candidates = [planner.candidate_keys(k) for k in range(n_layers)]
    planner.build([key for keys in candidates for key in keys])
    printed: dict[tuple, tuple] = {}  # layers with the same candidates print the same rasters
    for k in range(n_layers):
        cand = tuple(candidates[k])
        sig = printed.get(cand)
        if sig is None:
            sig = printed[cand] = tuple(key for key in cand if planner.raster(key) is not None)  # empty skipped
        keys = list(sig)
        if sig not in orders:
            orders[sig] = _nearest_neighbour_order([planner.raster(key) for key in keys], here)
            ends[sig] = _tour_ends(planner, keys, orders[sig])
        # Run the same tour forwards or backwards, whichever starts nearer the last layer's end.
        first, last = ends[sig]
        flip = bool(np.hypot(*(last - here)) < np.hypot(*(first - here)))
        if (sig, flip) not in built:
            order = orders[sig] if not flip else [(i, var, not rev) for i, var, rev in reversed(orders[sig])]
            built[(sig, flip)] = _layer_paths(planner, keys, order, width)
        paths = list(built[(sig, flip)])  # ToolPath objects are shared between layers: read-only
        if paths:
            here = paths[-1].points[-1]
        layers.append(Layer(index=k, z_mm=(k + 1) * h, height_mm=h, paths=paths))
    return Toolpaths(layers=layers)


def _tour_ends(planner, keys, order) -> tuple[np.ndarray, np.ndarray]:
    if not order:
        return np.zeros(2), np.zeros(2)
    i, var, rev = order[0]
    first = planner.raster(keys[i]).lines(var, rev)[0][0]
    i, var, rev = order[-1]
    last = planner.raster(keys[i]).lines(var, rev)[-1][-1]
    return first, last


def _check_blocks(blocks: list[Block], n_layers: int) -> None:
    for i, block in enumerate(blocks):
        first, stop = block.layers
        if not 0 <= first < stop <= n_layers:
            raise UserError(
                f"block {i} ({block.kind.value}) spans layers {first}..{stop} outside the pattern's 0..{n_layers}; "
                "the pattern is inconsistent (rebuild it)"
            )
        if not 0 < block.density <= 1:
            raise UserError(f"block {i} ({block.kind.value}) has density {block.density:g}; it must be in (0, 1]")
        outline = np.asarray(block.outline, dtype=float)
        if outline.ndim != 2 or outline.shape[0] < 3 or outline.shape[1] != 2 or not np.isfinite(outline).all():
            raise UserError(f"block {i} ({block.kind.value}) has no valid outline (need >= 3 finite xy points)")


def _layer_paths(planner, keys, order, width) -> list[ToolPath]:
    paths: list[ToolPath] = []
    pos = None
    for i, variant, rev in order:
        key = keys[i]
        kind = planner.blocks[key[0]].kind
        for pts in planner.raster(key).lines(variant, rev):
            start = pts[0]
            # The G-code stage travels to a layer's first point itself (with the Z move).
            if pos is not None and math.hypot(start[0] - pos[0], start[1] - pos[1]) > 1e-9:
                paths.append(ToolPath(np.array([pos, start]), kind, width, extrude=False))
            paths.append(ToolPath(pts, kind, width))
            pos = pts[-1]
    return paths


class _BlockRasterizer:
    """Rasters blocks on demand and remembers them: key = (block, neighbours, angle parity)."""

    def __init__(self, blocks: list[Block], width_mm: float, overlap_mm: float):
        self.blocks = blocks
        self.width = width_mm
        self.grow = overlap_mm / 2  # each side of an interface runs half the overlap into the other
        self.rings = _ccw_rings([np.asarray(b.outline, dtype=float) for b in blocks])
        sizes = np.array([len(r) for r in self.rings], dtype=int)
        if len(sizes):
            coords, owner = np.vstack(self.rings), np.repeat(np.arange(len(sizes)), sizes)
            self.polys = shapely.polygons(shapely.linearrings(coords, indices=owner))
        else:
            self.polys = np.empty(0, dtype=object)
        bad = ~shapely.is_valid(self.polys)
        if bad.any():
            self.polys[bad] = shapely.make_valid(self.polys[bad])
        self.fused = shapely.buffer(self.polys, _TOUCH_MM, join_style="mitre")
        self.convex = _convex_rings(self.rings)
        self.neighbours = self._find_neighbours()
        self.steady = [tuple(n) if all(_covers(blocks[j], blocks[i]) for j in n) else None
                       for i, n in enumerate(self.neighbours)]
        self.first = np.array([b.layers[0] for b in blocks], dtype=int)
        self.stop = np.array([b.layers[1] for b in blocks], dtype=int)
        self.porous = [b.density < 1 for b in blocks]
        self.keys_of_kind: dict[tuple, list[tuple]] = {}
        self.cache: dict[tuple, _Raster | None] = {}
        self.regions: dict[tuple, object] = {}

    def _find_neighbours(self) -> list[list[int]]:
        tree = shapely.STRtree(self.polys)
        pairs = tree.query(self.polys, predicate="dwithin", distance=_TOUCH_MM)
        out: list[list[int]] = [[] for _ in self.blocks]
        for a, b in pairs.T:
            if a != b and _layers_meet(self.blocks[a], self.blocks[b]):
                out[a].append(int(b))
        return out

    def candidate_keys(self, k: int) -> list[tuple]:
        """Keys of the rasters of the blocks on layer k, in pattern order (empty rasters included)."""
        here = (self.first <= k) & (k < self.stop)
        # A layer's keys depend on it only through which blocks it holds and its parity: a
        # pattern's layers are a few kinds, each made once (a Python loop over every block of
        # every layer was a third of this stage).
        kind = (here.tobytes(), k % 2)
        keys = self.keys_of_kind.get(kind)
        if keys is None:
            keys = self.keys_of_kind[kind] = []
            for i in np.flatnonzero(here).tolist():
                nbrs = self.steady[i]
                if nbrs is None:  # some neighbour covers only part of this block's layers
                    nbrs = tuple(j for j in self.neighbours[i] if here[j])
                keys.append((i, nbrs, k % 2 if self.porous[i] else 0))
        return list(keys)

    def raster(self, key: tuple) -> _Raster | None:
        if key not in self.cache:
            self.build([key])
        return self.cache[key]

    def build(self, keys) -> None:
        """Raster every key not yet rastered, all in one batch."""
        keys = [key for key in dict.fromkeys(keys) if key not in self.cache]
        pairs = list(dict.fromkeys((i, nbrs) for i, nbrs, _ in keys))
        insets = self._convex_regions([pair for pair in pairs if self.convex[pair[0]]])
        # Both angle parities of a porous block share its region.
        self._fill_regions([pair for pair in pairs if insets.get(pair) is None and pair not in self.regions])
        jobs = []
        for i, nbrs, parity in keys:
            block = self.blocks[i]
            angle = block.raster_angle_rad + parity * math.pi / 2
            spacing = self.width / block.density
            inset = insets.get((i, nbrs))
            if inset is not None:
                rings, region = [inset], None  # convex: every link between rows stays inside
            else:
                region = self.regions[(i, nbrs)]
                rings = _rings(region)
            if not rings:
                # Narrower than a line: one line down the middle, clipped to the block itself.
                rings, region, spacing = [self.rings[i]], self.polys[i], math.inf
            jobs.append((rings, region, angle, spacing, block.density >= 1))
        for key, (_, region, *_), polylines in zip(keys, jobs, _serpentines(jobs)):
            if not polylines:
                self.cache[key] = None
            elif region is None and len(polylines) == 1:
                self.cache[key] = _Raster(((polylines[0],), (_mirrored(polylines[0]),)))
            else:
                self.cache[key] = _Raster((tuple(polylines),))

    def _interface_edges(self, group: list[tuple], ring, d, length) -> np.ndarray:
        """Which edges of each block lie against a neighbour (tested a hair outside their midpoints)."""
        shared = np.zeros(length.shape, dtype=bool)
        tests = [(b, j) for b, (_, nbrs) in enumerate(group) for j in nbrs]
        if not tests:
            return shared
        normal_out = np.stack([d[..., 1], -d[..., 0]], axis=-1) / length[..., None]
        probe = (ring + d / 2) + normal_out * (_TOUCH_MM / 2)
        rows, nbr = np.array(tests).T
        at = probe[rows]  # (tests, n, 2)
        hit = shapely.contains_xy(np.repeat(self.fused[nbr], at.shape[1]), at[..., 0].ravel(), at[..., 1].ravel())
        np.logical_or.at(shared, rows, hit.reshape(len(tests), -1))
        return shared

    def _convex_regions(self, pairs: list[tuple]) -> dict[tuple, np.ndarray | None]:
        """Each convex block's edges moved in by half a line, interfaces out by half the overlap.

        Exact (no buffering) while the line centres stay inside the block and the block's
        corners each touch the outline; None otherwise, and the general shapely path
        takes over. Blocks with as many corners are done together.
        """
        by_size: dict[int, list[tuple]] = {}
        for pair in pairs:
            by_size.setdefault(len(self.rings[pair[0]]), []).append(pair)
        out: dict[tuple, np.ndarray | None] = {}
        for n, group in by_size.items():
            ring = np.stack([self.rings[i] for i, _ in group])  # (blocks, n, 2)
            nxt, prev = _NEXT(n), _PREV(n)
            d = ring[:, nxt] - ring
            length = np.hypot(d[..., 0], d[..., 1])
            bad = np.any(length < 1e-9, axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):  # the bad ones are dropped below
                shared = self._interface_edges(group, ring, d, length)
                # Two interfaces meeting at a corner may be a notch of the pattern's outline
                # (where two beams touch at a joint), which an edge-by-edge inset cannot see.
                bad |= np.any(shared & shared[:, prev], axis=1) | (self.grow > self.width / 2)
                offset = np.where(shared, self.width / 2 - self.grow, self.width / 2)
                n_in = np.stack([-d[..., 1], d[..., 0]], axis=-1) / length[..., None]  # CCW: interior on the left
                c = np.einsum("bij,bij->bi", n_in, ring) + offset  # edge k: n_in[k] . p = c[k]
                # Vertex k joins edge k-1 and edge k: Cramer's rule on the two offset lines.
                a1, b1, c1 = n_in[:, prev, 0], n_in[:, prev, 1], c[:, prev]
                a2, b2, c2 = n_in[..., 0], n_in[..., 1], c
                det = a1 * b2 - a2 * b1
                bad |= np.any(np.abs(det) < 1e-9, axis=1)
                pts = np.stack([(c1 * b2 - c2 * b1) / det, (a1 * c2 - a2 * c1) / det], axis=-1)
                nd = pts[:, nxt] - pts
                # An edge flipped: the inset lost a side (or vanished).
                bad |= np.any(np.einsum("bij,bij->bi", nd, d) <= 1e-9 * length, axis=1)
            out.update((pair, None if no else p) for pair, p, no in zip(group, pts, bad.tolist()))
        return out

    def _fill_regions(self, pairs: list[tuple[int, tuple[int, ...]]]) -> None:
        """Where line centres may go: each block grown into its neighbours, inset by half a line."""
        if not pairs:
            return
        parts = np.full((len(pairs), 1 + max(len(n) for _, n in pairs)), None, dtype=object)
        for r, (i, nbrs) in enumerate(pairs):
            parts[r, 0] = self.fused[i]
            parts[r, 1:1 + len(nbrs)] = self.fused[list(nbrs)]
        polys = self.polys[[i for i, _ in pairs]]
        # GEOS warns (divide by zero / invalid value) when a mitre buffer meets a sliver or a
        # collapsed part of the intersection; the result is still the right (possibly empty)
        # region, and an empty one falls back to a single centre line in build.
        with np.errstate(divide="ignore", invalid="ignore"):
            union = shapely.union_all(parts, axis=1)  # None padding is ignored
            grown = shapely.buffer(polys, self.grow, join_style="mitre") if self.grow > 0 else polys
            material = shapely.intersection(grown, union)
            regions = shapely.buffer(material, -(self.width / 2 + _TOUCH_MM), join_style="mitre")
        self.regions.update(zip(pairs, regions))


def _NEXT(n: int) -> np.ndarray:
    return (np.arange(n) + 1) % n


def _PREV(n: int) -> np.ndarray:
    return (np.arange(n) - 1) % n


def _ccw(ring: np.ndarray) -> np.ndarray:
    if len(ring) > 3 and np.all(ring[0] == ring[-1]):
        ring = ring[:-1]
    x, y = ring[:, 0], ring[:, 1]
    nxt = _NEXT(len(ring))
    area2 = float(x @ y[nxt] - x[nxt] @ y)
    return ring[::-1].copy() if area2 < 0 else ring


def _by_size(rings: list[np.ndarray]) -> dict[int, list[int]]:
    groups: dict[int, list[int]] = {}
    for i, r in enumerate(rings):
        groups.setdefault(len(r), []).append(i)
    return groups


def _ccw_rings(rings: list[np.ndarray]) -> list[np.ndarray]:
    """:func:`_ccw` of each ring, rings of a size together (a pattern has hundreds of blocks).

    A ring whose orientation the batched sums could misjudge (area next to round-off) is left
    to :func:`_ccw` itself.
    """
    out: list[np.ndarray | None] = [None] * len(rings)
    for n, idx in _by_size(rings).items():
        R = np.stack([rings[i] for i in idx])
        if n > 3:
            closed = np.all(R[:, 0] == R[:, -1], axis=1)
            for i in np.asarray(idx)[closed].tolist():
                out[i] = _ccw(rings[i])
            idx, R = np.asarray(idx)[~closed].tolist(), R[~closed]
        if not len(idx):
            continue
        nxt = _NEXT(n)
        x, y = R[..., 0], R[..., 1]
        area2 = np.einsum("ij,ij->i", x, y[:, nxt]) - np.einsum("ij,ij->i", x[:, nxt], y)
        size = np.einsum("ij,ij->i", np.abs(x), np.abs(y[:, nxt])) + np.einsum("ij,ij->i", np.abs(x[:, nxt]), np.abs(y))
        sure = np.abs(area2) > 1e-9 * size
        for k, i in enumerate(idx):
            out[i] = (R[k, ::-1].copy() if area2[k] < 0 else R[k]) if sure[k] else _ccw(rings[i])
    return out  # type: ignore[return-value]


def _convex_rings(rings: list[np.ndarray]) -> np.ndarray:
    """:func:`_is_convex` of each ring, rings of a size together."""
    out = np.zeros(len(rings), dtype=bool)
    for n, idx in _by_size(rings).items():
        R = np.stack([rings[i] for i in idx])
        nxt = _NEXT(n)
        d = R[:, nxt] - R
        dn = d[:, nxt]
        cross = d[..., 0] * dn[..., 1] - d[..., 1] * dn[..., 0]
        scale = np.abs(d).max(axis=(1, 2)) if n else np.zeros(len(idx))
        out[idx] = np.all(cross >= (-1e-9 * scale ** 2)[:, None], axis=1)
    return out


def _is_convex(ring: np.ndarray) -> bool:
    nxt = _NEXT(len(ring))
    d = ring[nxt] - ring
    dn = d[nxt]
    cross = d[:, 0] * dn[:, 1] - d[:, 1] * dn[:, 0]
    return bool(np.all(cross >= -1e-9 * float(np.max(np.abs(d))) ** 2))


def _covers(a: Block, b: Block) -> bool:
    """Block a is present on every layer of block b."""
    return a.layers[0] <= b.layers[0] and b.layers[1] <= a.layers[1]


def _layers_meet(a: Block, b: Block) -> bool:
    return a.layers[0] < b.layers[1] and b.layers[0] < a.layers[1]


# -- rastering one region ----------------------------------------------------------------

def _serpentines(jobs: list[tuple]) -> list[list[np.ndarray]]:
    """Raster lines across each job's rings joined boustrophedon-wise, all jobs in one batch.

    A job is (rings, region, angle_rad, spacing_mm, solid). Consecutive lines are linked
    when the link stays inside: always for a convex region (``region`` None), otherwise
    checked against ``region``.
    """
    frames = []
    for _, _, angle_rad, _, _ in jobs:
        c, s = math.cos(angle_rad), math.sin(angle_rad)
        frames.append(np.array([[c, s], [-s, c]]))  # rows: the raster direction and its normal
    segs = scan_segments([(job[0], f, job[3], job[4]) for job, f in zip(jobs, frames)], _MIN_SEGMENT_MM)
    ordered = [(sg.reshape(-1, 2) @ f).reshape(-1, 2, 2) for sg, f in zip(segs, frames)]  # pattern frame
    checked = [n for n, (job, o) in enumerate(zip(jobs, ordered)) if job[1] is not None and len(o) > 1]
    joined = {}
    if checked:
        links = np.concatenate([np.stack([ordered[n][:-1, 1], ordered[n][1:, 0]], axis=1) for n in checked])
        regions = np.array([jobs[n][1] for n in checked], dtype=object)
        inside = shapely.buffer(regions, _TOUCH_MM)
        ok = shapely.covers(np.repeat(inside, [len(ordered[n]) - 1 for n in checked]), shapely.linestrings(links))
        joined = dict(zip(checked, np.split(ok, np.cumsum([len(ordered[n]) - 1 for n in checked])[:-1])))
    out = []
    for n, o in enumerate(ordered):
        if not len(o):
            out.append([])
        elif n not in joined:
            out.append([o.reshape(-1, 2)])
        else:
            cuts = np.flatnonzero(~joined[n]) + 1
            out.append([part.reshape(-1, 2) for part in np.split(o, cuts)])
    return out


def _rings(geom) -> list[np.ndarray]:
    polys = getattr(geom, "geoms", [geom])
    rings = []
    for poly in polys:
        if poly.is_empty or poly.geom_type != "Polygon":
            continue
        rings.append(np.asarray(poly.exterior.coords)[:-1])
        rings.extend(np.asarray(r.coords)[:-1] for r in poly.interiors)
    return rings


# -- visiting order ------------------------------------------------------------------------

def _nearest_neighbour_order(rasters: list[_Raster], origin: np.ndarray) -> list[tuple[int, int, bool]]:
    """Greedy nearest-neighbour tour over the rasters; (index, variant, reversed) in print order.

    Every variant of a raster may be entered at either end. A pattern has a few hundred
    rasters, so each step measures every entry point still alive (one array operation; a
    KD-tree query per step cost more in Python than the whole scan): ties go to the
    lowest entry, i.e. the first raster in pattern order.
    """
    n = len(rasters)
    if n == 0:
        return []
    owner, variant, reverse, entry, exit_ = [], [], [], [], []
    for i, r in enumerate(rasters):
        for v, (start, end) in enumerate(r.ends()):
            for rev, (a, b) in ((False, (start, end)), (True, (end, start))):
                owner.append(i), variant.append(v), reverse.append(rev), entry.append(a), exit_.append(b)
    pts, exits = np.array(entry, dtype=float), np.array(exit_, dtype=float)
    px, py = pts[:, 0].copy(), pts[:, 1].copy()
    # A raster's entry points are contiguous: a visited raster's are cleared a slice at a time.
    count = np.bincount(owner, minlength=n)
    first = (np.cumsum(count) - count).tolist()
    count = count.tolist()
    dead = np.zeros(len(pts), dtype=bool)
    d2 = np.empty(len(pts))
    tmp = np.empty(len(pts))
    cx, cy = (float(c) for c in np.asarray(origin, dtype=float))
    order: list[tuple[int, int, bool]] = []
    for _ in range(n):
        np.subtract(px, cx, out=d2)
        np.multiply(d2, d2, out=d2)
        np.subtract(py, cy, out=tmp)
        np.multiply(tmp, tmp, out=tmp)
        d2 += tmp
        d2[dead] = np.inf
        pick = int(d2.argmin())
        b = owner[pick]
        dead[first[b]:first[b] + count[b]] = True
        order.append((b, variant[pick], reverse[pick]))
        cx, cy = exits[pick]
    return order
