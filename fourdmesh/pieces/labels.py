"""Join labels: the number both halves of a cut beam carry, printed, and read back from G-code.

A label is read like tally marks: a bar (two dots long) is five, a dot is one -- the coupons'
dots (calibration.coupons: same size, a line width apart) with bars so that numbers into the
tens still fit. The marks are an extra top layer.

Where they go, in order:

1. On the half beam itself: its passive ends first, a line width clear of the actuator (the
   toolpath stage overlaps blocks there); a shrinkage beam's marks that do not fit there go on
   its actuator, rastered along the beam like it (a top layer that shrinks with the layers
   under it bends nothing). A bending actuator's curve depends on its layers, so its marks
   stay on the passive ends -- and on a fine bending net there are none to speak of.
2. Else on a **tab**: a small full-height passive plate beside the half beam, held to it by a
   neck two lines wide at the beam's middle, a line width clear of it everywhere else. The
   marks sit in rows on the tab's top. A tab goes past the cut (the side where nothing of the
   piece is) or, when that is taken, into the hole beside the beam; it never touches another
   beam, joint, mark or tab, and keeps the piece inside the box it has on the bed. The neck
   is narrow so that the tab snaps off after the halves are matched, before they are joined.

A number that does not fit whole is not printed (half a number reads as another one);
pieces.json and assembly.svg still have it.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from ..pattern.model import Block, BlockKind, Pattern

BAR_VALUE = 5


def mark_geometry(profile) -> dict[str, float]:
    line = profile.process.line_width_mm
    dot = 2 * line  # as the coupons' dots (calibration.coupons.dot_size_mm)
    return {"dot": dot, "bar": 2 * dot + line, "gap": line, "margin": line / 2, "clear": line}


def tally(label: int) -> list[str]:
    """A label as marks: bars of five, then dots (13 -> bar bar dot dot dot)."""
    if label < 1:
        raise ValueError("join labels start at 1")
    return ["bar"] * (label // BAR_VALUE) + ["dot"] * (label % BAR_VALUE)


def read_tally(kinds: list[str]) -> int:
    return BAR_VALUE * kinds.count("bar") + kinds.count("dot")


def _area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _frame_rect(p0, u, nrm, s0, s1, t0, t1) -> np.ndarray:
    """The rectangle s0..s1 along u, t0..t1 along nrm from p0, counter-clockwise."""
    a, b = p0 + s0 * u, p0 + s1 * u
    poly = np.array([a + t0 * nrm, b + t0 * nrm, b + t1 * nrm, a + t1 * nrm])
    return poly if _area(poly) > 0 else poly[::-1]


# -- placing ---------------------------------------------------------------------------------------

def add_labels(pattern: Pattern, labels: dict[int, int], profile, *, box=None) -> tuple[Pattern, dict[int, bool]]:
    """Marks for each cut edge e -> label on one extra top layer; returns the pattern and, per
    edge, whether its label was printed (on the beam, else on a tab). ``box`` (W, H): the
    rectangle the piece must stay within in its own frame (a tab may not push it out).

    ``pattern.params["label_tabs"]`` lists, per edge with a tab, the tab's plate outline
    (pattern frame): where its marks are to be read."""
    from .joins import inner_normals

    if not labels:
        return pattern, {}
    flat = pattern.flat
    g = mark_geometry(profile)
    n = pattern.n_layers
    normals = inner_normals(flat, np.isin(np.arange(len(flat.edges)), list(labels)))
    extra, fitted, pending = [], {}, []
    for e, label in labels.items():
        p0 = flat.vertices[flat.edges[e, 0]]
        p1 = flat.vertices[flat.edges[e, 1]]
        u = (p1 - p0) / max(np.hypot(*(p1 - p0)), 1e-300)
        inward = normals[e]
        across = pattern.beam_width_mm / 4  # the middle of the half beam
        band = (p0, u, inward, across - g["dot"] / 2, across + g["dot"] / 2)  # where the marks run
        spans = [(s0, s1, near, BlockKind.PASSIVE) for s0, s1, near in _passive_spans(pattern, e, band)]
        if flat.method == "shrinkage":
            spans += [(s0, s1, True, BlockKind.ACTUATOR) for s0, s1 in _actuator_spans(pattern, e, band)]
        marks = tally(label)
        placed = _place_marks(marks, spans, g)
        if len(placed) < len(marks):
            pending.append((e, label))
            continue
        fitted[e] = True
        for _kind, s0, s1, _under in placed:
            poly = _frame_rect(p0, u, inward, s0, s1, across - g["dot"] / 2, across + g["dot"] / 2)
            # A PASSIVE block of the label layer whatever is under it, so no count of actuators changes.
            extra.append(Block(BlockKind.PASSIVE, poly, (n, n + 1), math.atan2(u[1], u[0]), 1.0, e))
    tabs = {}
    if pending:
        placer = _TabPlacer(pattern, extra, g, box)
        for e, label in pending:
            got = placer.place(e, tally(label), normals[e])
            fitted[e] = got is not None
            if got is None:
                continue
            plate, blocks = got
            tabs[str(e)] = np.round(plate, 4).tolist()
            extra.extend(blocks)
    if not extra:
        return pattern, fitted
    params = dict(pattern.params, label_layer=n)
    if tabs:
        params["label_tabs"] = tabs
    return replace(pattern, blocks=list(pattern.blocks) + extra, n_layers=n + 1, params=params), fitted


def _chord(st: np.ndarray, t: float) -> tuple[float, float] | None:
    """The s-range where the line at height t crosses a convex polygon given in (s, t)."""
    hits = []
    k = len(st)
    for i in range(k):
        (s0, t0), (s1, t1) = st[i], st[(i + 1) % k]
        if (t0 - t) * (t1 - t) <= 0 and t0 != t1:
            hits.append(s0 + (t - t0) / (t1 - t0) * (s1 - s0))
        elif t0 == t1 == t:
            hits += [s0, s1]
    return (min(hits), max(hits)) if hits else None


def _band_range(outline, band) -> tuple[float, float] | None:
    """The s-range over which a (convex) block covers the whole band the marks run in: a mitred
    end is slanted, and a mark past its slant would lie on the neighbouring beam."""
    p0, u, nrm, t_lo, t_hi = band
    o = np.asarray(outline, float)
    st = np.column_stack([(o - p0) @ u, (o - p0) @ nrm])
    lo, hi = _chord(st, t_lo), _chord(st, t_hi)
    if lo is None or hi is None or max(lo[0], hi[0]) >= min(lo[1], hi[1]):
        return None
    return max(lo[0], hi[0]), min(lo[1], hi[1])


def _passive_spans(pattern: Pattern, e: int, band) -> list[tuple[float, float, bool]]:
    """(start, stop, actuator_next_to_it) along the beam of each full-height passive part of edge e
    (the part of it that covers the marks' band)."""
    n = pattern.n_layers
    p0, u = band[0], band[1]
    spans, act = [], []
    for blk in pattern.blocks:
        if blk.edge != e:
            continue
        s = (np.asarray(blk.outline) - p0) @ u
        if blk.kind in (BlockKind.ACTUATOR, BlockKind.CONSTRAINT):
            act.append((float(s.min()), float(s.max())))
        elif blk.kind in (BlockKind.PASSIVE, BlockKind.POROUS) and blk.layers == (0, n):
            spans.append((float(s.min()), float(s.max()), _band_range(blk.outline, band)))
    out = []
    for s0, s1, covered in sorted(spans, key=lambda x: x[:2]):
        if covered is None:
            continue
        near_act = [a for a in act if abs(a[0] - s1) < 1e-6 or abs(a[1] - s0) < 1e-6]
        out.append((max(s0, covered[0]), min(s1, covered[1]), bool(near_act)))
    return out


def _actuator_spans(pattern: Pattern, e: int, band) -> list[tuple[float, float]]:
    n = pattern.n_layers
    out = []
    for blk in pattern.blocks:
        if blk.edge == e and blk.kind == BlockKind.ACTUATOR and blk.layers == (0, n):
            covered = _band_range(blk.outline, band)
            if covered is not None:
                out.append(covered)
    return out


def _place_marks(marks: list[str], spans, g) -> list[tuple[str, float, float, BlockKind]]:
    """Marks in order along the spans (passive ends first); each span keeps a margin at its ends
    and a line width more where it meets another kind of block."""
    placed = []
    i = 0
    for s0, s1, near_act, under in spans:
        lo, hi = s0 + g["margin"] + (g["clear"] if near_act else 0.0), s1 - g["margin"] - (g["clear"] if near_act else 0.0)
        pos = lo
        while i < len(marks):
            size = g[marks[i]]
            if pos + size > hi + 1e-9:
                break
            placed.append((marks[i], pos, pos + size, under))
            pos += size + g["gap"]
            i += 1
    return placed


def tab_rows(marks: list[str], row_mm: float, g) -> list[list[str]]:
    """The marks in rows no longer than ``row_mm`` (bars first, as read), or [] if one does not fit."""
    rows, cur, used = [], [], 0.0
    for m in marks:
        size = g[m] + (g["gap"] if cur else 0.0)
        if cur and used + size > row_mm + 1e-9:
            rows.append(cur)
            cur, used, size = [], 0.0, g[m]
        if size > row_mm + 1e-9:
            return []
        cur.append(m)
        used += size
    return rows + [cur] if cur else rows


class _TabPlacer:
    """Finds room for tabs among a pattern's blocks (and the tabs and marks placed so far)."""

    def __init__(self, pattern, extra_marks, g, box):
        import shapely
        from shapely.geometry import Polygon

        self.pattern, self.g = pattern, g
        self.n = pattern.n_layers
        self.polys = [Polygon(np.asarray(b.outline, float)).buffer(0) for b in pattern.blocks]
        self.edge_of = [b.edge for b in pattern.blocks]
        self.polys += [Polygon(np.asarray(b.outline, float)).buffer(0) for b in extra_marks]
        self.edge_of += [-2] * len(extra_marks)  # marks on other beams: obstacles like any block
        self.tree = shapely.STRtree(self.polys)
        self.shapely = shapely
        pts = np.vstack([np.asarray(b.outline, float) for b in pattern.blocks])
        self.lo, self.hi = pts.min(axis=0), pts.max(axis=0)
        self.box = box

    def _free(self, geom, e: int, *, own_ok: bool) -> bool:
        for i in self.tree.query(geom):
            if own_ok and self.edge_of[i] == e:
                continue
            if self.polys[i].intersects(geom):
                return False
        return True

    def _in_box(self, poly) -> bool:
        if self.box is None:
            return True
        lo = np.minimum(self.lo, poly.min(axis=0))
        hi = np.maximum(self.hi, poly.max(axis=0))
        w, h = hi - lo
        cw, ch = self.hi - self.lo  # a piece already over its box (it fit nowhere) may not grow
        return w <= max(self.box[0], cw) + 1e-9 and h <= max(self.box[1], ch) + 1e-9

    def place(self, e: int, marks: list[str], inward: np.ndarray):
        from shapely.geometry import Polygon

        pat, g = self.pattern, self.g
        flat = pat.flat
        p0 = flat.vertices[flat.edges[e, 0]]
        p1 = flat.vertices[flat.edges[e, 1]]
        L = float(np.hypot(*(p1 - p0)))
        u = (p1 - p0) / max(L, 1e-300)
        half = pat.beam_width_mm / 2
        line = g["clear"]
        neck_w = 2 * line
        # Row lengths, longest (the shallowest tab) first: up to the beam's own length.
        longest = max(L - 2 * line, g["bar"])
        row_lengths = sorted({longest, *(k * (g["bar"] + g["gap"]) - g["gap"] for k in range(1, 6))}, reverse=True)
        for side, t_start in ((-1.0, 0.0), (1.0, half)):  # past the cut first, then into the hole
            for row_mm in row_lengths:
                if row_mm > longest + 1e-9:
                    continue
                rows = tab_rows(marks, row_mm, g)
                if not rows:
                    continue
                length = max(sum(g[m] for m in r) + g["gap"] * (len(r) - 1) for r in rows) + 2 * g["margin"]
                depth = len(rows) * g["dot"] + (len(rows) - 1) * g["gap"] + 2 * g["margin"]
                for shift in (0.0, -0.25, 0.25, -0.4, 0.4):
                    mid = L / 2 + shift * L
                    if mid - neck_w / 2 < line or mid + neck_w / 2 > L - line:
                        continue
                    s0 = mid - length / 2
                    t_near = side * (t_start + line)  # a line width clear of the beam
                    t_far = side * (t_start + line + depth)
                    plate = _frame_rect(p0, u, inward, s0, s0 + length, t_near, t_far)
                    neck = _frame_rect(p0, u, inward, mid - neck_w / 2, mid + neck_w / 2, side * t_start, t_near)
                    plate_geom = Polygon(plate)
                    if not self._in_box(plate):
                        continue
                    # A line width clear of everything (its own beam is exactly that far).
                    if not self._free(plate_geom.buffer(0.99 * line), e, own_ok=False):
                        continue
                    if not self._free(Polygon(neck).buffer(-1e-6), e, own_ok=True) or \
                            not self._free(Polygon(neck).buffer(line / 2), e, own_ok=True):
                        continue
                    return plate, self._commit(e, plate, neck, rows, p0, u, inward, s0, t_near, side)
        return None

    def _commit(self, e, plate, neck, rows, p0, u, inward, s0, t_near, side) -> list[Block]:
        from shapely.geometry import Polygon

        g, n = self.g, self.n
        angle = math.atan2(u[1], u[0])
        # The tab and its neck belong to no beam (edge -1, vertex -1): the simulation and the
        # beam's figures see the beam alone; the marks are rastered along the beam, as on it.
        blocks = [Block(BlockKind.PASSIVE, plate, (0, n), angle, 1.0, -1, -1),
                  Block(BlockKind.PASSIVE, neck, (0, n), angle + math.pi / 2, 1.0, -1, -1)]
        t = t_near + side * g["margin"]
        for r in rows:
            s = s0 + g["margin"]
            for m in r:
                mark = _frame_rect(p0, u, inward, s, s + g[m], t, t + side * g["dot"])
                blocks.append(Block(BlockKind.PASSIVE, mark, (n, n + 1), angle, 1.0, -1, -1))
                s += g[m] + g["gap"]
            t += side * (g["dot"] + g["gap"])
        for b in blocks:
            self.polys.append(Polygon(np.asarray(b.outline, float)))
            self.edge_of.append(-2)
        self.tree = self.shapely.STRtree(self.polys)
        self.lo, self.hi = np.minimum(self.lo, plate.min(axis=0)), np.maximum(self.hi, plate.max(axis=0))
        return blocks


# -- reading labels back from G-code -------------------------------------------------------------

def top_layer_marks(lines: list[str], z_mm: float, tol_mm: float = 1e-3) -> list[np.ndarray]:
    """Extruded segments printed at height z, grouped into marks (touching segments): each an (k, 2)
    array of segment end points in bed coordinates."""
    from ..fabrication.machine import Machine
    from ..fabrication.tokens import read_program

    machine = Machine()  # the one model of G90/G91, M82/M83, G92, G20/G21 (issue 13)
    modal = ("G90", "G91", "M82", "M83", "G20", "G21", "G92", "G28")
    segs = []
    for chunk in read_program(lines):  # a chunk of lines at a time, as arrays: a program is ~10^5 lines
        moving = (chunk.code == 0) | (chunk.code == 1)
        before = np.cumsum(moving) - moving  # moves before each line of the chunk
        events = [(int(before[i]), cmd.code, cmd.params) for i, cmd in chunk.commands if cmd.code in modal]
        start = (machine.pos["X"], machine.pos["Y"])
        run = machine.program(chunk.words[moving], events)
        x, y, z = run.after["X"], run.after["Y"], run.after["Z"]
        x0, y0 = np.r_[start[0], x[:-1]], np.r_[start[1], y[:-1]]
        mark = (run.delta["E"] > 0) & (np.abs(z - z_mm) < tol_mm) & ((x != x0) | (y != y0))
        segs += [((a, b), (c, d)) for a, b, c, d in zip(x0[mark], y0[mark], x[mark], y[mark])]
    return _group(segs)


def _group(segs, join_mm: float = 1.0) -> list[np.ndarray]:
    if not segs:
        return []
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pts = np.asarray(segs, dtype=float)  # (s, 2, 2)
    ends = pts.reshape(-1, 2)
    tree = cKDTree(ends)
    pairs = tree.query_pairs(join_mm, output_type="ndarray")
    rows = np.r_[pairs[:, 0] // 2, np.arange(len(segs))] if len(pairs) else np.arange(len(segs))
    cols = np.r_[pairs[:, 1] // 2, np.arange(len(segs))] if len(pairs) else np.arange(len(segs))
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(len(segs),) * 2)
    _, lab = connected_components(g, directed=False)
    return [pts[lab == k].reshape(-1, 2) for k in range(int(lab.max()) + 1)]


def read_label(marks: list[np.ndarray], p0: np.ndarray, p1: np.ndarray, profile, half_width_mm: float,
               region=None) -> int:
    """The tally read from the marks lying along the beam p0 -> p1 (bed coordinates), or those
    inside ``region`` (an outline or a shapely polygon, bed coordinates: a tab's plate, or the
    half beam's own blocks, which a neighbour's marks near a joint cannot reach): a mark longer
    along the beam than 1.5 dots is a bar."""
    g = mark_geometry(profile)
    d = p1 - p0
    L = float(np.hypot(*d))
    u = d / max(L, 1e-300)
    nrm = np.array([-u[1], u[0]])
    plate = None
    if region is not None:
        import shapely
        from shapely.geometry import Polygon

        plate = (region if hasattr(region, "geom_type") else Polygon(np.asarray(region, float))).buffer(1e-6)
    kinds = []
    for m in marks:
        s, t = (m - p0) @ u, (m - p0) @ nrm
        if plate is not None:
            ok = bool(shapely.contains_xy(plate, m[:, 0], m[:, 1]).all())
        else:
            ok = s.min() >= -1e-6 and s.max() <= L + 1e-6 and np.abs(t).max() <= half_width_mm + 1e-6
        if ok:
            span = float(s.max() - s.min()) + profile.process.line_width_mm  # bead edges, not centres
            kinds.append("bar" if span > 1.5 * g["dot"] else "dot")
    return read_tally(kinds)
