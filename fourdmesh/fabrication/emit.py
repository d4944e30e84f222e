"""The G-code body: toolpaths -> lines, a pure function (:func:`emit_body`).

Absolute XYZ (G90) and relative E (M83). Extrusion per mm of path is the bead's cross
section -- a rectangle with rounded ends, ``(w - h) h + pi (h/2)^2`` (Slic3r's flow
model), times the profile's extrusion multiplier -- over the filament's cross-section.

Only what changes is written: an axis that does not move is left out, and F appears only
when the feedrate changes. Travels longer than ``retract_min_travel_mm`` retract (and hop
by ``z_hop_mm`` when set). Comments follow what slicer G-code viewers read: PrusaSlicer's
``;LAYER_CHANGE`` / ``;Z:`` / ``;HEIGHT:`` / ``;WIDTH:`` and Cura's ``;LAYER:n``; ``;TYPE:``
carries the block kind (passive, actuator, constraint, joint, porous).

Alongside the text the body records every move as numbers -- the values its words parse
back to, NaN for a word left out -- so that the program can be estimated and checked
without reading its text again. The header, the start and end templates and the progress
(M73) lines are :mod:`fourdmesh.fabrication.gcode`'s.

Layers share ToolPath objects: each distinct extrusion path is formatted once (numpy, for
all of them together), and a layer whose paths and entry state repeat an earlier layer's
replays its lines with only the Z numbers changed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..pattern.model import Layer, ToolPath, Toolpaths
from .tokens import fmt_num


@dataclass
class Body:
    """The layers' lines, where their layer comments are, and every move as numbers."""

    lines: list[str]
    layer_lines: list[int]  # index of each ";LAYER:n" line
    change_lines: list[int]  # index of each ";LAYER_CHANGE" line
    moves: tuple  # (line index, x, y, z, e, f) columns, NaN for a word left out


def emit_body(toolpaths: Toolpaths, profile) -> Body:
    """The lines of every layer, in order, for ``profile`` (toolpaths already on the bed).

    A layer lying on the bed prints at the first-layer feed (coupon sets stack groups of
    different layer heights, each with its own first layer).
    """
    emitter = _Emitter(profile)
    emitter.prepare(toolpaths)
    for layer in toolpaths.layers:
        emitter.layer(layer, layer.z_mm <= layer.height_mm + 1e-6)
    return Body(emitter.lines, emitter.layer_lines, emitter.change_lines, emitter.moves())


def extrusion_per_mm(profile, layer_height_mm: float, width_mm: float) -> float:
    """Filament mm per mm of bead (relative E)."""
    h, w = float(layer_height_mm), float(width_mm)
    bead_mm2 = (max(w - h, 0.0) * h + math.pi * (h / 2) ** 2) * profile.process.extrusion_multiplier
    filament_mm2 = math.pi * profile.filament_diameter_mm ** 2 / 4
    return bead_mm2 / filament_mm2


class _Emitter:
    """Turns layers into G-code lines, tracking position, feed and retraction.

    Alongside the text it records every move as numbers -- the values its words parse
    back to, NaN for a word left out -- so that the program can be estimated and checked
    without reading its text again.
    """

    def __init__(self, profile):
        self.profile = profile
        pr = profile.process
        self.print_feed = pr.print_feed_mm_min
        self.first_feed = pr.first_layer_feed_mm_min or pr.print_feed_mm_min
        self.lines: list[str] = []
        self.layer_lines: list[int] = []  # index of each ";LAYER:n" line
        self.change_lines: list[int] = []  # index of each ";LAYER_CHANGE" line
        self.x = self.y = self.z = None
        self.f: float | None = None
        self.retracted = False
        self.kind = None
        self.width = None
        self.filament_mm = 0.0
        self.fmt3: dict[float, str] = {}
        self.strokes: dict[tuple, tuple] = {}
        self.fmt5: dict[float, str] = {}
        self.feed_words: dict[float, tuple[str, float]] = {}
        self.singles: list[tuple] = []  # (line, x, y, z, e, f) of moves written one by one
        self.runs: list[tuple] = []  # (first line, stroke rows (k, 3) x y e, z, f) of stroke runs
        self.z_lines: list[tuple] = []  # (line, is a hop, feed word) of each Z move
        self.layer_cache: dict[tuple, tuple] = {}
        self.layer_moves: list[tuple] = []  # (first line, rows, layer z, hop z) of each layer
        pr = profile.process
        self.retract_text = fmt_num(pr.retract_mm, 5)
        self.retract_e = float(self.retract_text)

    def _n3(self, value: float) -> str:
        text = self.fmt3.get(value)
        if text is None:
            text = self.fmt3[value] = fmt_num(value)
        return text

    def _feed(self, feed: float) -> str:
        if self.f == feed:
            return ""
        self.f = feed
        return self._feed_word(feed)[0]

    def _feed_word(self, feed: float) -> tuple[str, float]:
        """(" F<feed>", the number it reads back as)."""
        word = self.feed_words.get(feed)
        if word is None:
            text = fmt_num(feed, 1)
            word = self.feed_words[feed] = (f" F{text}", float(text))
        return word

    def _move(self, text: str, x=math.nan, y=math.nan, z=math.nan, e=math.nan) -> None:
        self.singles.append((len(self.lines), x, y, z, e, self._feed_word(self.f)[1]))
        self.lines.append(text)

    def retract(self) -> None:
        pr = self.profile.process
        if pr.retract_mm > 0 and not self.retracted:
            feed = self._feed(pr.retract_feed_mm_min)
            self._move(f"G1 E-{self.retract_text}{feed}", e=-self.retract_e)
            self.filament_mm -= pr.retract_mm
            self.retracted = True

    def unretract(self) -> None:
        pr = self.profile.process
        if self.retracted:
            feed = self._feed(pr.retract_feed_mm_min)
            self._move(f"G1 E{self.retract_text}{feed}", e=self.retract_e)
            self.filament_mm += pr.retract_mm
            self.retracted = False

    def z_to(self, z: float, hop: bool = False) -> None:
        z = round(float(z), 3)
        if self.z != z:
            feed = self._feed(self.profile.process.z_feed_mm_min)
            self.z_lines.append((len(self.lines), hop, feed))
            self._move(f"G1 Z{self._n3(z)}{feed}", z=z)
            self.z = z

    def travel_to(self, x: float, y: float, layer_z: float) -> None:
        pr = self.profile.process
        x, y = round(float(x), 3), round(float(y), 3)  # float(): numpy scalars round slowly
        if self.x == x and self.y == y:
            return
        far = self.x is None or math.hypot(x - self.x, y - self.y) > pr.retract_min_travel_mm
        hop = far and pr.z_hop_mm > 0
        if far:
            self.retract()
        if hop:
            self.z_to(layer_z + pr.z_hop_mm, hop=True)
        words = (f" X{self._n3(x)}" if x != self.x else "") + (f" Y{self._n3(y)}" if y != self.y else "")
        feed = self._feed(pr.travel_feed_mm_min)
        self._move(f"G0{words}{feed}", x=x, y=y)
        self.x, self.y = x, y
        if hop:
            self.z_to(layer_z)

    def layer(self, layer: Layer, first: bool) -> None:
        """One layer's lines. Layers with the same paths, entered in the same state, differ
        only in their Z numbers: the first is written, the others replay it."""
        z = layer.z_mm
        feed = self.first_feed if first else self.print_feed
        z_here = round(float(z), 3)
        key = (tuple(map(id, layer.paths)), feed, layer.height_mm, self.x, self.y, self.f, self.retracted,
               self.kind, self.width, self.z == z_here)
        self.change_lines.append(len(self.lines))
        self.lines += [";LAYER_CHANGE", f";Z:{fmt_num(z)}", f";HEIGHT:{fmt_num(layer.height_mm)}"]
        self.layer_lines.append(len(self.lines))
        self.lines.append(f";LAYER:{layer.index}")
        z_hop = round(float(z + self.profile.process.z_hop_mm), 3)
        if self.profile.process.z_hop_mm > 0 and z_hop - z_here < 1e-3:
            key = None  # a hop too small to tell apart from the layer: never replayed
        replay = self.layer_cache.get(key) if key is not None else None
        if replay is not None:
            self._replay(replay, z_here, z_hop)
            return
        base, n_z, filament = len(self.lines), len(self.z_lines), self.filament_mm
        self.singles, self.runs = [], []
        self._layer_body(layer, feed, z)
        rows = self._layer_rows(base, z_hop)
        self.layer_moves.append((base, rows, z_here, z_hop))
        if key is None:
            return
        z_lines = [(i - base, hop, feed_word) for i, hop, feed_word in self.z_lines[n_z:]]
        moved_z = len(self.z_lines) > n_z  # else self.z is still the layer below's
        exit_state = (self.x, self.y, self.z == z_hop if moved_z else None, self.f, self.retracted,
                      self.kind, self.width)
        self.layer_cache[key] = (self.lines[base:], rows, z_lines, exit_state, self.filament_mm - filament)

    def _layer_rows(self, base: int, z_hop: float) -> np.ndarray:
        """This layer's moves as rows (line - base, x, y, z code, e, f); z code: NaN no Z word,
        0 the layer's Z, 1 the hop's."""
        single = np.array(self.singles, dtype=float).reshape(-1, 6)
        single[:, 3] = np.where(np.isnan(single[:, 3]), np.nan, single[:, 3] == z_hop)
        if self.runs:
            firsts, rows, _, fs = zip(*self.runs)
            sizes = np.fromiter(map(len, rows), np.int64, len(rows))
            offsets = np.arange(int(sizes.sum())) - np.repeat(np.cumsum(sizes) - sizes, sizes)
            line = np.repeat(np.array(firsts, dtype=float), sizes) + offsets
            xye = np.concatenate(rows)
            run = np.column_stack([line, xye[:, 0], xye[:, 1], np.full(len(line), np.nan), xye[:, 2],
                                   np.repeat(np.array(fs), sizes)])
            single = np.concatenate([single, run])
        single = single[np.argsort(single[:, 0], kind="stable")]
        single[:, 0] -= base
        return single

    def _replay(self, replay, z_here: float, z_hop: float) -> None:
        lines, rows, z_lines, exit_state, filament = replay
        base = len(self.lines)
        lines = list(lines)
        for i, hop, feed_word in z_lines:
            lines[i] = f"G1 Z{self._n3(z_hop if hop else z_here)}{feed_word}"
            self.z_lines.append((base + i, hop, feed_word))
        self.lines += lines
        self.layer_moves.append((base, rows, z_here, z_hop))
        self.x, self.y, hop, self.f, self.retracted, self.kind, self.width = exit_state
        if hop is not None:
            self.z = z_hop if hop else z_here
        self.filament_mm += filament

    def _layer_body(self, layer: Layer, feed: float, z: float) -> None:
        first = next((p for p in layer.paths if p.extrude and len(p.points)), None)  # not a list of all
        if first is None:
            return
        x, y = first.points[0]
        if self.x is not None and math.hypot(x - self.x, y - self.y) > self.profile.process.retract_min_travel_mm:
            self.retract()
        self.z_to(z)  # up first, then across: the nozzle never drags over the layer below
        widths: dict[float, float] = {}
        for path in layer.paths:
            if path.extrude and len(path.points):
                if path.width_mm not in widths:
                    widths[path.width_mm] = extrusion_per_mm(self.profile, layer.height_mm, path.width_mm)
                self.extrude(path, widths[path.width_mm], feed, z)
            elif len(path.points):
                self.travel_to(path.points[-1][0], path.points[-1][1], z)

    def extrude(self, path: ToolPath, e_per_mm: float, feed: float, z: float) -> None:
        # Formatted once for all layers by prepare(): layers share ToolPath objects.
        start, lines, end, filament_mm, rows = self.strokes[(id(path), e_per_mm)]
        self.travel_to(start[0], start[1], z)
        if path.kind != self.kind:
            self.lines.append(f";TYPE:{path.kind.value}")
            self.kind = path.kind
        if path.width_mm != self.width:
            self.lines.append(f";WIDTH:{fmt_num(path.width_mm)}")
            self.width = path.width_mm
        if not lines:
            return
        self.unretract()
        first = len(self.lines)
        self.lines.append(lines[0] + self._feed(feed))
        self.lines.extend(lines[1:])
        self.runs.append((first, rows, math.nan, self._feed_word(feed)[1]))
        self.filament_mm += filament_mm
        self.x, self.y = end

    def prepare(self, toolpaths: Toolpaths) -> None:
        """Format every distinct extrusion path at once (numpy), before the layers are written."""
        e_per: dict[tuple[float, float], float] = {}
        todo: dict[tuple, ToolPath] = {}
        distinct = {(tuple(map(id, layer.paths)), layer.height_mm): layer for layer in toolpaths.layers}
        for layer in distinct.values():  # layers with the same paths and height make the same strokes
            for path in layer.paths:
                if path.extrude and len(path.points):
                    hw = (layer.height_mm, path.width_mm)
                    if hw not in e_per:
                        e_per[hw] = extrusion_per_mm(self.profile, *hw)
                    todo.setdefault((id(path), e_per[hw]), path)
        todo = {k: p for k, p in todo.items() if k not in self.strokes}
        if todo:
            self.strokes.update(zip(todo, self._strokes([p.points for p in todo.values()],
                                                        np.array([k[1] for k in todo]))))

    def _strokes(self, point_arrays, e_per_mm: np.ndarray) -> list[tuple]:
        """(start, G1 lines without F, end, filament mm, rows x y e) of each extrusion path, column-wise."""
        sizes = np.fromiter(map(len, point_arrays), np.int64, len(point_arrays))
        starts = np.cumsum(sizes) - sizes
        pts = np.round(np.concatenate([np.asarray(a, dtype=float) for a in point_arrays]), 3)
        d = np.diff(pts, axis=0)
        seg = np.hypot(d[:, 0], d[:, 1])
        e = np.round(seg * np.repeat(e_per_mm, sizes)[1:], 5)
        inside = np.ones(len(d), bool)
        inside[starts[1:] - 1] = False  # the step from one path's end to the next one's start
        moved_x, moved_y = d[:, 0] != 0, d[:, 1] != 0
        keep = inside & (moved_x | moved_y)
        to, de = pts[1:][keep], e[keep]
        lines = g1_lines(to[:, 0], to[:, 1], de, moved_x[keep], moved_y[keep])
        if lines is None:  # a number not rounded to its digits (none is): spelled one by one
            sx, sy, se = number_words(to[:, 0], self.fmt3, 3), number_words(to[:, 1], self.fmt3, 3), \
                number_words(de, self.fmt5, 5)
            lines = [f"G1 X{x} Y{y} E{w}" if a and b else f"G1 Y{y} E{w}" if b else f"G1 X{x} E{w}"
                     for x, y, w, a, b in zip(sx.tolist(), sy.tolist(), se.tolist(), moved_x[keep].tolist(),
                                              moved_y[keep].tolist())]
        rows = np.column_stack([to, de])
        kept_before = np.concatenate([[0], np.cumsum(keep)]).tolist()
        filament = np.concatenate([[0.0], np.cumsum(e)]).tolist()  # bookkeeping only: not written
        ends = starts + sizes - 1
        firsts, lasts = pts[starts].tolist(), pts[ends].tolist()
        out = []
        for s, t, first, last in zip(starts.tolist(), ends.tolist(), firsts, lasts):
            a, b = kept_before[s], kept_before[t]
            out.append(((first[0], first[1]), lines[a:b], (last[0], last[1]), filament[t] - filament[s], rows[a:b]))
        return out

    def moves(self):
        """Every move in line order: (line index, x, y, z, e, f) columns, NaN for a word left out."""
        parts = [np.zeros((0, 6))]
        for base, rows, z_here, z_hop in self.layer_moves:
            part = rows.copy()
            part[:, 0] += base
            code = rows[:, 3]
            part[:, 3] = np.where(np.isnan(code), np.nan, np.where(code == 1, z_hop, z_here))
            parts.append(part)
        m = np.concatenate(parts)
        return m[:, 0].astype(np.int64), m[:, 1], m[:, 2], m[:, 3], m[:, 4], m[:, 5]


def number_words(values: np.ndarray, memo: dict[float, str], digits: int) -> np.ndarray:
    """The text of each number (memoised: raster rows repeat the same few values)."""
    uniq, inverse = np.unique(values, return_inverse=True)
    floats = uniq.tolist()
    known = [memo.get(v) for v in floats]
    fmt = f"%.{digits}f"
    for i, text in enumerate(known):
        if text is None:  # _num: fixed digits, trailing zeros and point stripped, "-0" -> "0"
            v = floats[i]
            text = (fmt % v).rstrip("0").rstrip(".")  # Python's % on floats: 2.5x numpy's char functions
            known[i] = memo[v] = "0" if text in ("-0", "") else text
    texts = np.empty(len(uniq), dtype=object)
    texts[:] = known
    return texts[inverse.reshape(-1)]


def g1_lines(x: np.ndarray, y: np.ndarray, e: np.ndarray, with_x: np.ndarray, with_y: np.ndarray) -> list[str] | None:
    """``G1 X<x> Y<y> E<e>`` per row (X or Y left out where not ``with_``), numbers as fmt_num
    writes them with 3, 3 and 5 digits: one character table for all the lines. None when a
    number is not already rounded to its digits (then spell them with :func:`number_words`)."""
    fields = [_rounded_table(x, 3), _rounded_table(y, 3), _rounded_table(e, 5)]
    if any(f is None for f in fields):
        return None
    tx, ty, te = fields
    tx[~with_x] = 0
    ty[~with_y] = 0
    n = len(x)

    def tag(text: str) -> np.ndarray:  # the same characters on every row
        return np.broadcast_to(np.frombuffer(text.encode(), np.uint8), (n, len(text)))

    prefix_x, prefix_y = tag(" X").copy(), tag(" Y").copy()
    prefix_x[~with_x] = 0
    prefix_y[~with_y] = 0
    table = np.hstack([tag("G1"), prefix_x, tx, prefix_y, ty, tag(" E"), te, tag("\n")])
    return table.tobytes().translate(None, b"\0").decode("ascii").split("\n")[:-1]


def _rounded_table(values: np.ndarray, digits: int) -> np.ndarray | None:
    """:func:`_decimal_table` of values already rounded to ``digits``; None if one is not."""
    scale = 10.0 ** digits
    with np.errstate(invalid="ignore"):
        k = np.rint(values * scale)
        if not ((k / scale == values) & (np.abs(k) < 1e12)).all():
            return None
    return _decimal_table(k.astype(np.int64), digits)


def _decimal_table(k: np.ndarray, digits: int) -> np.ndarray:
    """The characters of ``fmt_num(k / 10**digits, digits)`` of each integer k, a row each.

    Fixed columns -- sign, whole digits, point, fraction digits -- NUL where a character is
    left out (leading zeros, trailing zeros, the point of a whole number): dropping the NULs
    from the table's bytes leaves the texts, for a separator column after each row.
    """
    a = np.abs(k)
    unit = 10 ** digits
    q, r = a // unit, a % unit
    n_frac = np.zeros(len(k), dtype=np.int64)  # fraction digits before the trailing zeros
    for p in range(digits):
        n_frac += r % 10 ** (digits - p) != 0
    n_int = len(str(int(q.max(initial=0))))
    table = np.zeros((len(k), 1 + n_int + 1 + digits), dtype=np.uint8)
    table[:, 0] = np.where(k < 0, ord("-"), 0)
    for i in range(n_int):
        place = 10 ** (n_int - 1 - i)
        table[:, 1 + i] = np.where((q >= place) | (place == 1), ord("0") + q // place % 10, 0)
    table[:, 1 + n_int] = np.where(n_frac > 0, ord("."), 0)
    for j in range(digits):
        table[:, 2 + n_int + j] = np.where(j < n_frac, ord("0") + r // 10 ** (digits - 1 - j) % 10, 0)
    return table
