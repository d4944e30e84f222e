"""Toolpaths -> G-code text (paper, "Printing path and G-code generation").

Absolute XYZ (G90) and relative E (M83). Extrusion per mm of path is the bead's cross
section -- a rectangle with rounded ends, ``(w - h) h + pi (h/2)^2`` (Slic3r's flow
model), times the profile's extrusion multiplier -- over the filament's cross-section.

Only what changes is written: an axis that does not move is left out, and F appears only
when the feedrate changes. Travels longer than ``retract_min_travel_mm`` retract (and hop
by ``z_hop_mm`` when set). Comments follow what slicer G-code viewers read: PrusaSlicer's
``;LAYER_CHANGE`` / ``;Z:`` / ``;HEIGHT:`` / ``;WIDTH:`` and Cura's ``;LAYER:n``,
``;LAYER_COUNT:``, ``;TIME:``, ``;Filament used:``; ``;TYPE:`` carries the block kind
(passive, actuator, constraint, joint, porous).

The header's time, the ``M73 P<percent> R<minutes>`` progress at each layer and the
summary come from :mod:`fourdmesh.estimate` run on the program itself -- on the numbers the
emitter recorded for each move (what its words read back as), which gives the estimate of
the text without parsing it again. Every program is checked with
:func:`fourdmesh.gcodeparse.scan_safety` before it is returned: the templates as text, the
body by its extremes (it is plain absolute moves), the whole text again on a violation to
name the line. A bug here must never produce a file that leaves the build volume or
overheats.

Layers share ToolPath objects: each distinct extrusion path is formatted once (numpy, for
all of them together), and a layer whose paths and entry state repeat an earlier layer's
replays its lines with only the Z numbers changed.

Entry points: :func:`place_on_bed`, then :func:`build_gcode` (lines + summary + estimate,
so a caller need not estimate again), or its shorthands :func:`gcode_lines` and
:func:`write_gcode` (atomic). The program is::

    ; fourdmesh <version>: <title>           header: ;TIME: ;Filament used: ;LAYER_COUNT:
    ...                                      ;MINX..;MAXZ, time/filament/weight/size, meta
    <profile start template>  G90  M83  M73 P0 R<min>
    ;LAYER_CHANGE ;Z: ;HEIGHT: ;LAYER:n  M73 P.. R..   then per block ;TYPE:<kind> ;WIDTH:
    ...
    M73 P100 R0  <profile end template>
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import __version__
from .errors import GcodeError, UserError
from .estimate import Estimate, EstimateStream
from .fsutil import atomic_writer
from .gcodeparse import limits_from_profile, scan_safety
from .machine import Machine, parse_line
from .pattern import Layer, ToolPath, Toolpaths
from .placement import check_on_bed, part_extent, place_on_bed  # noqa: F401 - gcode.place_on_bed, .part_extent


@dataclass
class GcodeSummary:
    """What a written program holds, for the report."""

    time_s: float  # motion + dwell, as estimated
    heat_up_s: float
    filament_mm: float
    weight_g: float
    size_mm: tuple[float, float, float]  # L (x) x W (y) x H (z) of the printed part
    layers: int
    lines: int
    moves: int
    path: Path | None = None

    def as_dict(self) -> dict:
        return {
            "time_s": round(self.time_s, 1), "heat_up_s": round(self.heat_up_s, 1),
            "filament_mm": round(self.filament_mm, 1), "weight_g": round(self.weight_g, 2),
            "size_mm": [round(v, 2) for v in self.size_mm], "layers": self.layers,
            "lines": self.lines, "moves": self.moves, "path": str(self.path) if self.path else None,
        }


@dataclass
class GcodeProgram:
    """A built program: its lines, the summary, and the estimate the header was made from."""

    lines: list[str]
    summary: GcodeSummary
    estimate: Estimate


def extrusion_per_mm(profile, layer_height_mm: float, width_mm: float) -> float:
    """Filament mm per mm of bead (relative E)."""
    h, w = float(layer_height_mm), float(width_mm)
    bead_mm2 = (max(w - h, 0.0) * h + math.pi * (h / 2) ** 2) * profile.process.extrusion_multiplier
    filament_mm2 = math.pi * profile.filament_diameter_mm ** 2 / 4
    return bead_mm2 / filament_mm2


def weight_g(profile, filament_mm: float) -> float:
    volume_cm3 = filament_mm * math.pi * profile.filament_diameter_mm ** 2 / 4 / 1000
    return volume_cm3 * profile.material.density_g_cm3


# -- writing ------------------------------------------------------------------------

def _num(value: float, digits: int = 3) -> str:
    text = f"{value:.{digits}f}".rstrip("0").rstrip(".")
    return "0" if text in ("-0", "") else text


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
        self.retract_text = _num(pr.retract_mm, 5)
        self.retract_e = float(self.retract_text)

    def _n3(self, value: float) -> str:
        text = self.fmt3.get(value)
        if text is None:
            text = self.fmt3[value] = _num(value)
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
            text = _num(feed, 1)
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
        self.lines += [";LAYER_CHANGE", f";Z:{_num(z)}", f";HEIGHT:{_num(layer.height_mm)}"]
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
        prints = [p for p in layer.paths if p.extrude]
        if not prints:
            return
        x, y = prints[0].points[0]
        if self.x is not None and math.hypot(x - self.x, y - self.y) > self.profile.process.retract_min_travel_mm:
            self.retract()
        self.z_to(z)  # up first, then across: the nozzle never drags over the layer below
        widths: dict[float, float] = {}
        for path in layer.paths:
            if path.extrude:
                if path.width_mm not in widths:
                    widths[path.width_mm] = extrusion_per_mm(self.profile, layer.height_mm, path.width_mm)
                self.extrude(path, widths[path.width_mm], feed, z)
            elif len(path.points):
                self.travel_to(path.points[-1][0], path.points[-1][1], z)

    def extrude(self, path: ToolPath, e_per_mm: float, feed: float, z: float) -> None:
        key = (id(path), e_per_mm)
        stroke = self.strokes.get(key)
        if stroke is None:  # layers share ToolPath objects: format each stroke once
            stroke = self.strokes[key] = self._stroke(path, e_per_mm)
        start, lines, end, filament_mm, rows = stroke
        self.travel_to(start[0], start[1], z)
        if path.kind != self.kind:
            self.lines.append(f";TYPE:{path.kind.value}")
            self.kind = path.kind
        if path.width_mm != self.width:
            self.lines.append(f";WIDTH:{_num(path.width_mm)}")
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

    def _stroke(self, path: ToolPath, e_per_mm: float):
        """(start, G1 lines without F, end, filament mm, rows x y e) of one extrusion path."""
        pts = np.round(np.asarray(path.points, dtype=float), 3)
        seg = np.hypot(*np.diff(pts, axis=0).T)
        e = np.round(seg * e_per_mm, 5)
        lines = []
        x, y = start = (float(pts[0, 0]), float(pts[0, 1]))
        f3, f5 = self.fmt3, self.fmt5
        kept = []
        for i, ((px, py), de) in enumerate(zip(pts[1:].tolist(), e.tolist())):
            if px == x and py == y:
                continue
            # Raster rows repeat the same few coordinates and lengths: memoised formatting.
            sx = f3.get(px) or f3.setdefault(px, _num(px))
            sy = f3.get(py) or f3.setdefault(py, _num(py))
            se = f5.get(de) or f5.setdefault(de, _num(de, 5))
            if px == x:
                lines.append(f"G1 Y{sy} E{se}")
            elif py == y:
                lines.append(f"G1 X{sx} E{se}")
            else:
                lines.append(f"G1 X{sx} Y{sy} E{se}")
            kept.append(i)
            x, y = px, py
        rows = np.column_stack([pts[1:][kept], e[kept]]) if kept else np.zeros((0, 3))
        return start, lines, (x, y), float(e.sum()), rows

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
        """_stroke for many paths: the same numbers and words, formatted column-wise."""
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
        sx, sy, se = self._words(to[:, 0], self.fmt3, 3), self._words(to[:, 1], self.fmt3, 3), \
            self._words(de, self.fmt5, 5)
        mx, my = moved_x[keep], moved_y[keep]
        words = np.empty(len(de), dtype=object)
        words[:] = " E"
        words = words + se
        both = mx & my
        words[both] = "G1 X" + sx[both] + " Y" + sy[both] + words[both]
        words[~mx] = "G1 Y" + sy[~mx] + words[~mx]
        words[~my] = "G1 X" + sx[~my] + words[~my]
        lines = words.tolist()
        rows = np.column_stack([to, de])
        kept_before = np.concatenate([[0], np.cumsum(keep)])
        out = []
        for s, n in zip(starts.tolist(), sizes.tolist()):
            a, b = int(kept_before[s]), int(kept_before[s + n - 1])
            first, last = pts[s], pts[s + n - 1]
            out.append(((float(first[0]), float(first[1])), lines[a:b], (float(last[0]), float(last[1])),
                        float(e[s:s + n - 1].sum()), rows[a:b]))
        return out

    @staticmethod
    def _words(values: np.ndarray, memo: dict[float, str], digits: int) -> np.ndarray:
        """The text of each number (memoised: raster rows repeat the same few values)."""
        uniq, inverse = np.unique(values, return_inverse=True)
        texts = np.empty(len(uniq), dtype=object)
        known = [memo.get(v) for v in uniq.tolist()]
        new = [i for i, t in enumerate(known) if t is None]
        if new:  # _num, column-wise: fixed digits, trailing zeros and point stripped, "-0" -> "0"
            fixed = np.char.mod(f"%.{digits}f", uniq[new])
            stripped = np.char.rstrip(np.char.rstrip(fixed, "0"), ".").tolist()
            for i, text in zip(new, stripped):
                known[i] = memo[float(uniq[i])] = "0" if text in ("-0", "") else text
        texts[:] = known
        return texts[inverse.reshape(-1)]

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


def _duration(seconds: float) -> str:
    """PrusaSlicer's style: 1d 2h 3m 4s, leading zero units left out."""
    s = int(round(seconds))
    d, s = divmod(s, 86400)
    h, s = divmod(s, 3600)
    m, s = divmod(s, 60)
    parts = [f"{d}d"] if d else []
    if d or h:
        parts.append(f"{h}h")
    if d or h or m:
        parts.append(f"{m}m")
    parts.append(f"{s}s")
    return " ".join(parts)


def _header(profile, title: str, meta: dict, est: Estimate, extent, layers: int, height_mm: float) -> list[str]:
    x0, y0, x1, y1, top = extent
    filament_mm = est.filament_mm
    grams = weight_g(profile, filament_mm)
    clean = lambda v: " ".join(str(v).split())  # noqa: E731 - one line per value
    lines = [
        f"; fourdmesh {__version__}: {clean(title)}",
        f"; printer: {clean(profile.name)}" + (f" ({Path(profile.source).name})" if profile.source else ""),
        ";FLAVOR:Marlin",
        f";TIME:{int(round(est.time_s))}",
        f";Filament used: {filament_mm / 1000:.4f}m",
        f";Layer height: {_num(height_mm)}",
        f";LAYER_COUNT:{layers}",
        f";MINX:{_num(x0)}", f";MINY:{_num(y0)}", ";MINZ:0",
        f";MAXX:{_num(x1)}", f";MAXY:{_num(y1)}", f";MAXZ:{_num(top)}",
        f"; estimated printing time (normal mode) = {_duration(est.time_s)}",
        f"; estimated heat-up time = {_duration(est.heat_up_s)}",
        f"; filament used [mm] = {filament_mm:.2f}",
        f"; filament used [cm3] = {filament_mm * math.pi * profile.filament_diameter_mm ** 2 / 4 / 1000:.3f}",
        f"; filament used [g] = {grams:.2f}",
        f"; size: L {x1 - x0:.2f} x W {y1 - y0:.2f} x H {top:.2f} mm",
        f"; material: {clean(profile.material.name)}, {_num(profile.temperatures.hotend_c, 1)} C hotend, "
        f"{_num(profile.temperatures.bed_c, 1)} C bed",
    ]
    lines += [f"; {clean(k)}: {clean(v)}" for k, v in (meta or {}).items()]
    return lines


def build_gcode(toolpaths: Toolpaths, profile, *, title: str, meta: dict | None = None) -> GcodeProgram:
    """The program with its summary and estimate (what gcode_lines / write_gcode use).

    The estimate's checkpoints index the returned lines (header and M73 lines included),
    so a job manager can use them for its ETA as they are.
    """
    extent = part_extent(toolpaths)
    check_on_bed(extent, profile)
    emitter = _Emitter(profile)
    emitter.prepare(toolpaths)
    for layer in toolpaths.layers:
        # A layer lying on the bed prints at the first-layer feed (coupon sets stack groups
        # of different layer heights, each with its own first layer).
        emitter.layer(layer, layer.z_mm <= layer.height_mm + 1e-6)
    body, marks = emitter.lines, emitter.layer_lines
    start = profile.render("start")
    start += _body_modes(start)
    end = profile.render("end")
    moves = emitter.moves()
    est = _estimate(start, body, end, moves, emitter, profile, title)
    at = dict(est.checkpoints)
    total = est.time_s
    # M73 goes right after each ";LAYER:n" line, with the time at which that layer starts.
    out_body: list[str] = []
    prev = 0
    for idx in marks:
        out_body.extend(body[prev:idx + 1])
        out_body.append(_m73(at.get(len(start) + idx, 0.0), total))
        prev = idx + 1
    out_body.extend(body[prev:])
    layers = len(toolpaths.layers)
    header = _header(profile, title, meta or {}, est, extent, layers, toolpaths.layers[0].height_mm)
    lines = header + start + [_m73(0.0, total)] + out_body + ["M73 P100 R0"] + end
    _check_safe_moves(header + start + [_m73(0.0, total)], moves, ["M73 P100 R0"] + end, lines, profile, title)
    est.checkpoints = _shift_checkpoints(est.checkpoints, len(header), len(start), len(body), marks)
    est.lines = len(lines)
    summary = GcodeSummary(
        time_s=total, heat_up_s=est.heat_up_s, filament_mm=est.filament_mm,
        weight_g=weight_g(profile, est.filament_mm),
        size_mm=(float(extent[2] - extent[0]), float(extent[3] - extent[1]), float(extent[4])),
        layers=layers, lines=len(lines), moves=est.moves,
    )
    return GcodeProgram(lines, summary, est)


def _body_modes(start: list[str]) -> list[str]:
    """The modes the body is written in -- absolute XYZ, relative E, and millimetres when the
    start template leaves the printer in inches (G20): the body's numbers are mm."""
    machine = Machine()
    for line in start:
        cmd = parse_line(line)
        if cmd is not None:
            machine.apply(cmd.code, cmd.params)
    return ["G90", "M83"] + (["G21"] if machine.inches else [])


def _shift_checkpoints(points, n_header: int, n_start: int, n_body: int, marks: list[int]):
    """Map line indices of start + body + end to the final file (header and M73s added)."""
    marks_arr = np.asarray(marks, dtype=int)
    out = []
    for i, t in points:
        if i < n_start:
            j = n_header + i
        elif i < n_start + n_body:
            k = i - n_start
            j = n_header + n_start + 1 + k + int(np.searchsorted(marks_arr, k, side="left"))
        else:
            j = n_header + n_start + 1 + n_body + len(marks) + 1 + (i - n_start - n_body)
        out.append((j, t))
    return out


def _m73(t: float, total: float) -> str:
    percent = int(100 * t / total) if total > 0 else 0
    remaining_min = int(math.ceil(max(total - t, 0.0) / 60))
    return f"M73 P{min(percent, 99)} R{remaining_min}"


def _estimate(start: list[str], body: list[str], end: list[str], moves, emitter: _Emitter, profile,
              title: str) -> Estimate:
    """estimate_lines(start + body + end), the body's moves taken from their numbers."""
    stream = EstimateStream(profile, source=title)
    stream.lines(start)
    if stream.takes_moves:
        stream.moves(len(body), *moves, layer_change=emitter.change_lines, layer_colon=emitter.layer_lines)
    else:  # a start template that leaves inches (G20) on: read the body as the printer will
        stream.lines(body)
    stream.lines(end)
    return stream.finish()


def _check_safe_moves(before: list[str], moves, after: list[str], lines: list[str], profile, title: str) -> None:
    """:func:`_check_safe` of the program, its body taken from the numbers of its moves.

    The body is plain absolute moves (no G92, G28 or temperatures), so whether any of them
    leaves the volume is whether its extremes do: the scan reads the templates with three
    moves standing in for the body -- to its low corner, its high corner and where it ends.
    On a violation the whole text is scanned again, for the offending line.
    """
    _, *xyz, _, _ = moves
    stand_in = []
    if len(xyz[0]):
        if not all(np.isfinite(a[~np.isnan(a)]).all() for a in xyz):
            _check_safe(lines, profile, title)
        for pick in (np.nanmin, np.nanmax, _last_number):
            words = [f"{axis}{float(pick(a))!r}" for axis, a in zip("XYZ", xyz) if (~np.isnan(a)).any()]
            stand_in.append("G1 " + " ".join(words))
    if next(iter(scan_safety(before + stand_in + after, limits_from_profile(profile), max_violations=1)), None):
        _check_safe(lines, profile, title)
        raise GcodeError(f"{title}: refusing to write G-code for '{profile.name}': a move leaves the build volume")


def _last_number(a: np.ndarray) -> float:
    return a[~np.isnan(a)][-1]


def _check_safe(lines: list[str], profile, title: str) -> None:
    for violation in scan_safety(lines, limits_from_profile(profile), max_violations=1):
        raise GcodeError(
            f"{title}: refusing to write G-code for '{profile.name}': {violation} "
            "(a bug in fourdmesh or in the profile's start/end G-code)"
        )


def gcode_lines(toolpaths: Toolpaths, profile, *, title: str, meta: dict | None = None) -> list[str]:
    """The whole program (header, start template, layers, end template), one string a line."""
    return build_gcode(toolpaths, profile, title=title, meta=meta).lines


def write_gcode(path, toolpaths: Toolpaths, profile, *, title: str, meta: dict | None = None) -> GcodeSummary:
    """Write the program atomically (no half-written file on failure); return its summary."""
    program = build_gcode(toolpaths, profile, title=title, meta=meta)
    with atomic_writer(path) as fh:
        fh.write("\n".join(program.lines))
        fh.write("\n")
    program.summary.path = Path(path)
    return program.summary
