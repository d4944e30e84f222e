"""Beds of a design in pieces: each piece's own print (toolpaths, placement, G-code) and small
pieces sharing a bed (placement.pack_on_beds) in one G-code."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class BedPlan:
    """One print: the pieces on it and, when several share it, its own G-code (else the piece's)."""

    name: str
    pieces: list[int]
    gcode: list[str] | None = None
    extent_mm: tuple[float, float, float, float] | None = None


def back_end(pattern, profile, title: str, info: dict):
    """Toolpaths, placement and G-code of one piece (as design's one-piece back end)."""
    from ..fabrication.gcode import build_gcode
    from ..fabrication.placement import part_extent, place_on_bed
    from ..fabrication.toolpath import plan_toolpaths

    local = plan_toolpaths(pattern, profile)
    placed = place_on_bed(local, profile)
    offset = _first_point(placed) - _first_point(local)
    x0, y0, x1, y1, _ = part_extent(placed)
    info["placement"] = {"offset_mm": [round(float(v), 4) for v in offset],
                         "bed_extent_mm": [float(x0), float(y0), float(x1), float(y1)]}
    meta = {"method": pattern.flat.method, "edges": int(len(pattern.flat.edges)),
            "infeasible_edges": int((~pattern.feasible).sum())}
    program = build_gcode(placed, profile, title=title, meta=meta)
    return placed, program.lines, program.estimate


def _first_point(toolpaths) -> np.ndarray:
    for layer in toolpaths.layers:
        for path in layer.paths:
            if len(path.points):
                return np.asarray(path.points[0], float)
    return np.zeros(2)



def pack_beds(pieces: list, profile, title: str, *, gap_mm: float) -> list[BedPlan]:
    """Small pieces share a bed (placement.pack_on_beds); a shared bed gets one G-code of all its
    pieces, layer by layer (they have the same layers), each piece where the packing put it."""
    from ..fabrication.gcode import build_gcode
    from ..pattern.model import Layer, Toolpaths
    from ..fabrication.placement import centre_shift, pack_on_beds, part_extent, translate

    ext = [part_extent(pc.result.toolpaths) for pc in pieces]
    sizes = [(e[2] - e[0], e[3] - e[1]) for e in ext]
    layers = {(pc.result.pattern.n_layers, pc.result.pattern.layer_height_mm) for pc in pieces}
    spots = pack_on_beds(sizes, profile, gap_mm=gap_mm) if len(layers) == 1 else \
        [(i, *ext[i][:2]) for i in range(len(pieces))]
    groups: dict[int, list[int]] = {}
    for i, (b, _, _) in enumerate(spots):
        groups.setdefault(b, []).append(i)
    plans = []
    for number, b in enumerate(sorted(groups, key=lambda b: min(groups[b])), start=1):
        members = groups[b]
        for i in members:
            pieces[i].bed = number
        if len(members) == 1:
            plans.append(BedPlan(f"bed-{number}", members, None, tuple(ext[members[0]][:4])))
            continue
        moved = [translate(pieces[i].result.toolpaths, (spots[i][1] - ext[i][0], spots[i][2] - ext[i][1]))
                 for i in members]
        merged = Toolpaths([Layer(k, layer.z_mm, layer.height_mm, [p for tp in moved for p in tp.layers[k].paths])
                            for k, layer in enumerate(moved[0].layers)])
        merged = translate(merged, centre_shift(part_extent(merged), profile))  # the group centred
        names = ", ".join(pieces[i].name for i in members)
        program = build_gcode(merged, profile, title=f"{title} bed-{number} ({names})",
                              meta={"pieces": names})
        plans.append(BedPlan(f"bed-{number}", members, program.lines, tuple(part_extent(merged)[:4])))
    return plans
