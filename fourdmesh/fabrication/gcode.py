"""Toolpaths -> a G-code program (paper, "Printing path and G-code generation").

The program is the body (:func:`fourdmesh.fabrication.emit.emit_body`, a pure function of the
toolpaths) framed by the profile's start and end templates, a header, and progress::

    ; fourdmesh <version>: <title>           header: ;TIME: ;Filament used: ;LAYER_COUNT:
    ...                                      ;MINX..;MAXZ, time/filament/weight/size, meta
    <profile start template>  G90  M83  M73 P0 R<min>
    ;LAYER_CHANGE ;Z: ;HEIGHT: ;LAYER:n  M73 P.. R..   then per block ;TYPE:<kind> ;WIDTH:
    ...
    M73 P100 R0  <profile end template>

The header's time, the ``M73 P<percent> R<minutes>`` progress at each layer and the
summary come from :mod:`fourdmesh.fabrication.estimate` run on the program itself -- on the numbers the
body recorded for each move (what its words read back as), which gives the estimate of
the text without parsing it again. Every program is checked with
:func:`fourdmesh.fabrication.safety.scan_safety` before it is returned: the templates as text, the
body by its extremes (it is plain absolute moves), the whole text again on a violation to
name the line. A bug here must never produce a file that leaves the build volume or
overheats.

Entry points: :func:`fourdmesh.fabrication.placement.place_on_bed` (also here as ``place_on_bed``), then
:func:`build_gcode` (lines + summary + estimate, so a caller need not estimate again) or
:func:`write_gcode` (atomic).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import __version__, durations
from .emit import Body, emit_body
from .tokens import fmt_num
from ..errors import GcodeError
from .estimate import Estimate, EstimateStream
from ..fsutil import atomic_writer
from .safety import limits_from_profile, scan_safety
from .machine import Machine
from .tokens import parse_line
from ..pattern.model import Toolpaths
from .placement import check_on_bed, part_extent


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


def weight_g(profile, filament_mm: float) -> float:
    volume_cm3 = filament_mm * math.pi * profile.filament_diameter_mm ** 2 / 4 / 1000
    return volume_cm3 * profile.material.density_g_cm3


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
        f";Layer height: {fmt_num(height_mm)}",
        f";LAYER_COUNT:{layers}",
        f";MINX:{fmt_num(x0)}", f";MINY:{fmt_num(y0)}", ";MINZ:0",
        f";MAXX:{fmt_num(x1)}", f";MAXY:{fmt_num(y1)}", f";MAXZ:{fmt_num(top)}",
        f"; estimated printing time (normal mode) = {durations.slicer(est.time_s)}",
        f"; estimated heat-up time = {durations.slicer(est.heat_up_s)}",
        f"; filament used [mm] = {filament_mm:.2f}",
        f"; filament used [cm3] = {filament_mm * math.pi * profile.filament_diameter_mm ** 2 / 4 / 1000:.3f}",
        f"; filament used [g] = {grams:.2f}",
        f"; size: L {x1 - x0:.2f} x W {y1 - y0:.2f} x H {top:.2f} mm",
        f"; material: {clean(profile.material.name)}, {fmt_num(profile.temperatures.hotend_c, 1)} C hotend, "
        f"{fmt_num(profile.temperatures.bed_c, 1)} C bed",
    ]
    lines += [f"; {clean(k)}: {clean(v)}" for k, v in (meta or {}).items()]
    return lines


def build_gcode(toolpaths: Toolpaths, profile, *, title: str, meta: dict | None = None) -> GcodeProgram:
    """The program with its summary and estimate (what write_gcode writes).

    The estimate's checkpoints index the returned lines (header and M73 lines included),
    so a job manager can use them for its ETA as they are.
    """
    extent = part_extent(toolpaths)
    check_on_bed(extent, profile)
    body = emit_body(toolpaths, profile)
    start = profile.render("start")
    start += _body_modes(start)
    end = profile.render("end")
    est = _estimate(start, body, end, profile, title)
    total = est.time_s
    layers = len(toolpaths.layers)
    header = _header(profile, title, meta or {}, est, extent, layers, toolpaths.layers[0].height_mm)
    before = header + start + [_m73(0.0, total)]
    after = ["M73 P100 R0"] + end
    lines = before + with_progress(body, est, len(start)) + after
    _check_safe_moves(before, body.moves, after, lines, profile, title)
    est.checkpoints = _shift_checkpoints(est.checkpoints, len(header), len(start), len(body.lines), body.layer_lines)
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


def with_progress(body: Body, est: Estimate, n_before: int) -> list[str]:
    """The body with an ``M73`` after each ``;LAYER:n`` line: the time at which that layer
    starts (``est`` of the program, the body's lines ``n_before`` lines into it)."""
    at = dict(est.checkpoints)
    out: list[str] = []
    prev = 0
    for idx in body.layer_lines:
        out.extend(body.lines[prev:idx + 1])
        out.append(_m73(at.get(n_before + idx, 0.0), est.time_s))
        prev = idx + 1
    out.extend(body.lines[prev:])
    return out


def _m73(t: float, total: float) -> str:
    percent = int(100 * t / total) if total > 0 else 0
    remaining_min = int(math.ceil(max(total - t, 0.0) / 60))
    return f"M73 P{min(percent, 99)} R{remaining_min}"


def _estimate(start: list[str], body: Body, end: list[str], profile, title: str) -> Estimate:
    """estimate_lines(start + body + end), the body's moves taken from their numbers."""
    stream = EstimateStream(profile, source=title)
    stream.lines(start)
    stream.moves(len(body.lines), *body.moves, layer_change=body.change_lines, layer_colon=body.layer_lines)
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
        # The numbers the moves write, per axis (NaN: no word): fmin/fmax pass over NaN, and an
        # infinity among them is their extreme -- one pass each, no copy of the column.
        lows, highs = [float(np.fmin.reduce(a)) for a in xyz], [float(np.fmax.reduce(a)) for a in xyz]
        given = [not math.isnan(v) for v in lows]
        if not all(math.isfinite(v) for v, g in zip(lows + highs, given + given) if g):
            _check_safe(lines, profile, title)
        lasts = [_last(a) if g else math.nan for a, g in zip(xyz, given)]
        for picked in (lows, highs, lasts):
            words = [f"{axis}{v!r}" for axis, v, g in zip("XYZ", picked, given) if g]
            stand_in.append("G1 " + " ".join(words))
    if next(iter(scan_safety(before + stand_in + after, limits_from_profile(profile), max_violations=1)), None):
        _check_safe(lines, profile, title)
        raise GcodeError(f"{title}: refusing to write G-code for '{profile.name}': a move leaves the build volume")


def _last(a: np.ndarray) -> float:
    """The last number that is not NaN (searched from the end a block at a time)."""
    stop = len(a)
    while stop > 0:
        block = a[max(stop - 4096, 0):stop]
        hit = np.flatnonzero(~np.isnan(block))
        if len(hit):
            return float(block[hit[-1]])
        stop -= len(block)
    return math.nan


def _check_safe(lines: list[str], profile, title: str) -> None:
    for violation in scan_safety(lines, limits_from_profile(profile), max_violations=1):
        raise GcodeError(
            f"{title}: refusing to write G-code for '{profile.name}': {violation} "
            "(a bug in fourdmesh or in the profile's start/end G-code)"
        )


def write_gcode(path, toolpaths: Toolpaths, profile, *, title: str, meta: dict | None = None) -> GcodeSummary:
    """Write the program atomically (no half-written file on failure); return its summary."""
    program = build_gcode(toolpaths, profile, title=title, meta=meta)
    with atomic_writer(path) as fh:
        fh.write("\n".join(program.lines))
        fh.write("\n")
    program.summary.path = Path(path)
    return program.summary
