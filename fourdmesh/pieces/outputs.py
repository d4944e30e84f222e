"""Writing a design in pieces: OUTDIR/piece-N/ (each a whole design), pieces.json, assembly.svg,
report.txt/json with the totals -- all staged in one folder beside OUTDIR, then moved in.

``pieces.json``::

    {"format": 1, "method", "title",
     "pieces": [{"name", "folder", "bed", "edge_of_whole": [...]}],
     "beds": [{"name", "gcode", "pieces": [names]}],
     "joins": [{"label", "a": [piece name, edge index], "b": [...], "length_after_mm": [a, b],
                "target_mm", "mismatch_pct"}]}

Edge indices are those of each piece's pattern.json; ``edge_of_whole`` numbers the edges of
the mesh the pieces were cut from (the decimated surface, or the bending method's net).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


ONE_PIECE_FILES = ("pattern.gcode", "pattern.json", "preview.svg", "simulation.json", "predicted.obj")
PIECE_FILES = ("pattern.gcode", "pattern.json", "preview.svg", "report.txt", "report.json", "simulation.json",
               "predicted.obj")
COLOURS = ("#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf", "#8c564b", "#e377c2")


def pieces_json(result) -> dict:
    names = [p.name for p in result.pieces]
    return {
        "format": 1, "method": result.method, "title": result.title,
        "pieces": [{"name": p.name, "folder": p.name, "bed": p.bed,
                    "edge_of_whole": [int(e) for e in p.edge_of_whole]} for p in result.pieces],
        "beds": [{"name": b.name, "gcode": bed_gcode_name(result, b), "pieces": [names[i] for i in b.pieces],
                  "extent_mm": None if b.extent_mm is None else [round(float(v), 3) for v in b.extent_mm]}
                 for b in beds_of(result)],
        "joins": [{"label": j.label, "a": [names[j.a[0]], int(j.a[1])], "b": [names[j.b[0]], int(j.b[1])],
                   "length_after_mm": [round(float(x), 5) for x in j.length_after_mm],
                   "target_mm": round(j.target_mm, 5), "mismatch_pct": round(100 * j.mismatch, 5)}
                  for j in result.joins],
    }


def beds_of(result):
    from .beds import BedPlan

    return result.beds or [BedPlan(f"bed-{p.bed}", [i]) for i, p in enumerate(result.pieces)]


def shared_beds(result) -> bool:
    return any(b.gcode is not None for b in beds_of(result))


def bed_gcode_name(result, bed) -> str:
    """Where a bed's print is: bed-N.gcode at the top once pieces share beds (every bed then has
    one, each a complete print), else its one piece's pattern.gcode."""
    return f"{bed.name}.gcode" if shared_beds(result) else f"{result.pieces[bed.pieces[0]].name}/pattern.gcode"


def totals_report(result) -> dict:
    from ..report import hms

    reps = [p.result.report() for p in result.pieces]
    time_s = sum(r["estimate"]["time_s"] for r in reps)
    unlabelled = sum(1 for p in result.pieces for ok in p.label_fits.values() if not ok)
    return {
        "title": result.title, "method": result.method, "surface": result.surface_source,
        "profile": result.profile.name, "why_pieces": result.reason,
        "pieces": len(result.pieces), "beds": len(beds_of(result)),
        "cut_length_mm": round(result.partition.cut_length_mm, 2),
        "beam_length_mm": round(result.length_mm, 2),
        "fidelity": None if result.fidelity is None else {**result.fidelity.as_dict(),
                                                           "bound_mm": None if result.bound_mm is None
                                                           else round(result.bound_mm, 3)},
        "joins": len(result.joins), "join_mismatch_max_pct": round(100 * result.max_mismatch, 5),
        "join_labels_not_printed": unlabelled,
        "estimate": {"time_s": round(time_s, 1), "time": hms(time_s),
                     "filament_mm": round(sum(r["estimate"]["filament_mm"] for r in reps), 1),
                     "filament_g": round(sum(r["estimate"]["filament_g"] for r in reps), 1)},
        "feasibility": {"feasible": result.feasible,
                        "infeasible_count": sum(r["feasibility"]["infeasible_count"] for r in reps)},
        "per_piece": [{"name": p.name, "bed": p.bed, "size_mm": r["size_mm"], "edges": r["counts"]["edges"],
                       "cut_edges": int(p.cut.sum()), "infeasible": r["feasibility"]["infeasible_count"],
                       "time": r["estimate"]["time"],
                       "max_stretch": r.get("geometry", {}).get("max_stretch"),
                       "fidelity": None if p.fidelity is None else p.fidelity.as_dict(),
                       "label_tabs": len(p.result.pattern.params.get("label_tabs", {}))}
                      for p, r in zip(result.pieces, reps)],
        "timings_s": {k: round(v, 3) for k, v in result.timings.items()},
        "notes": list(result.notes),
    }


def format_totals(rep: dict) -> str:
    lines = [f"{rep['title']}: {rep['pieces']} pieces on {rep['beds']} beds ({rep['method']}, {rep['profile']})",
             f"why in pieces: {rep['why_pieces'] or '-'}",
             f"cut {rep['cut_length_mm']:.1f} mm along {rep['joins']} joins; halves' lengths after triggering "
             f"differ by at most {rep['join_mismatch_max_pct']:.4f} %",
             (f"the pieces together deviate at most {rep['fidelity']['max_mm']:.2f} mm from the surface "
              f"({rep['fidelity']['max_pct_of_diagonal']:.2f} % of its diagonal; bound "
              + (f"{rep['fidelity']['bound_mm']:.2f} mm)" if rep['fidelity']['bound_mm'] is not None else "none)")
              if rep.get("fidelity") else "fidelity: not measured"),
             f"total print time {rep['estimate']['time']}, filament {rep['estimate']['filament_mm'] / 1000:.2f} m "
             f"({rep['estimate']['filament_g']:.1f} g)",
             "all edges feasible" if rep["feasibility"]["feasible"] else
             f"{rep['feasibility']['infeasible_count']} INFEASIBLE edges (see each piece's report.txt)", ""]
    for p in rep["per_piece"]:
        s = p["size_mm"]
        lines.append(f"  {p['name']} (bed {p['bed']}): {s['x']:.1f} x {s['y']:.1f} x {s['z']:.2f} mm, "
                     f"{p['edges']} beams ({p['cut_edges']} half beams on cuts), {p['infeasible']} infeasible, "
                     f"{p['time']}" + (f"; {p['fidelity']['max_mm']:.2f} mm = {p['fidelity']['max_pct_of_diagonal']:.2f} % "
                                       "from its part of the surface" if p.get("fidelity") else ""))
    if rep["join_labels_not_printed"]:
        lines.append(f"{rep['join_labels_not_printed']} half beams carry no label (no room): see assembly.svg")
    lines += ["", "Join the halves with the same label (tally: a bar is 5, a dot 1) side by side: "
              + ("after triggering (shrinkage)." if rep["method"] == "shrinkage" else "before triggering (bending).")]
    tabs = sum(p.get("label_tabs", 0) for p in rep["per_piece"])
    if tabs:
        lines.append(f"{tabs} labels are on tabs beside their half beams (no room on the beam): match the halves, "
                     "then snap each tab off at its neck before joining them.")
    lines += [f"note: {n}" for n in rep["notes"]]
    return "\n".join(lines) + "\n"


def assembly_svg(result, size_px: float = 800.0) -> str:
    """The pieces in their 3D arrangement seen from above (x right, y up), one colour each."""
    V = result.vertices_3d[:, :2]
    lo, hi = V.min(axis=0), V.max(axis=0)
    span = max(float((hi - lo).max()), 1e-9)
    pad = 30.0
    k = (size_px - 2 * pad) / span
    h = (hi[1] - lo[1]) * k + 2 * pad + 30

    def xy(p):
        return pad + (p[0] - lo[0]) * k, h - 30 - pad - (p[1] - lo[1]) * k

    out = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{size_px:.0f}" height="{h:.0f}" '
           f'viewBox="0 0 {size_px:.0f} {h:.0f}">', '<rect width="100%" height="100%" fill="white"/>',
           f'<text x="{pad}" y="20" font-family="sans-serif" font-size="14">{_esc(result.title)}: '
           f'{len(result.pieces)} pieces, seen from above</text>']
    for i, pc in enumerate(result.pieces):
        colour = COLOURS[i % len(COLOURS)]
        for e in pc.edge_of_whole:
            (x0, y0), (x1, y1) = xy(V[result.edges[e, 0]]), xy(V[result.edges[e, 1]])
            out.append(f'<line x1="{x0:.1f}" y1="{y0:.1f}" x2="{x1:.1f}" y2="{y1:.1f}" stroke="{colour}" '
                       'stroke-width="2"/>')
        c = xy(V[np.unique(result.edges[pc.edge_of_whole])].mean(axis=0))
        out.append(f'<text x="{c[0]:.1f}" y="{c[1]:.1f}" font-family="sans-serif" font-size="16" '
                   f'fill="{colour}" text-anchor="middle">{pc.name}</text>')
    for j in result.joins:
        e = result.pieces[j.a[0]].edge_of_whole[j.a[1]]
        (x0, y0), (x1, y1) = xy(V[result.edges[e, 0]]), xy(V[result.edges[e, 1]])
        out.append(f'<line x1="{x0:.1f}" y1="{y0:.1f}" x2="{x1:.1f}" y2="{y1:.1f}" stroke="black" '
                   'stroke-width="4" stroke-dasharray="4 3"/>')
        out.append(f'<text x="{(x0 + x1) / 2:.1f}" y="{(y0 + y1) / 2 - 4:.1f}" font-family="sans-serif" '
                   f'font-size="12" text-anchor="middle">{j.label}</text>')
    out.append("</svg>")
    return "\n".join(out) + "\n"


def _esc(text: str) -> str:
    return str(text).replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def write_pieces(result, outdir, *, gcode: bool | None = None) -> dict[str, Path]:
    """Write every piece and the top files; returns relative name -> path of what was written.

    G-code (every piece's) only when every piece is feasible or infeasible edges are allowed,
    as for one piece. Stale one-piece outputs and piece folders beyond the count are removed.
    """
    from ..outputs import check_outdir, pattern_json, publish_outputs, simulation_files
    from ..pattern.preview import svg_text
    from ..report import format_report

    outdir = Path(outdir)
    check_outdir(outdir)
    with_gcode = (result.feasible or result.options.allow_infeasible) if gcode is None else gcode
    contents: dict[str, str] = {}
    for pc in result.pieces:
        rep = pc.result.report()
        pj = pattern_json(pc.result)
        pj["piece"] = {"name": pc.name, "edge_of_whole": [int(e) for e in pc.edge_of_whole],
                       "join_labels": {str(e): lab for e, lab in pc.labels.items()}}
        contents[f"{pc.name}/pattern.json"] = json.dumps(pj, separators=(",", ":")) + "\n"
        contents[f"{pc.name}/preview.svg"] = svg_text(pc.result.pattern, title=pc.result.title)
        contents[f"{pc.name}/report.txt"] = format_report(rep)
        contents[f"{pc.name}/report.json"] = json.dumps(rep, indent=2) + "\n"
        if with_gcode:
            contents[f"{pc.name}/pattern.gcode"] = "\n".join(pc.result.gcode) + "\n"
        contents.update({f"{pc.name}/{k}": v for k, v in simulation_files(pc.result).items()})
    if with_gcode and shared_beds(result):
        for b in beds_of(result):
            lines = b.gcode if b.gcode is not None else result.pieces[b.pieces[0]].result.gcode
            contents[f"{b.name}.gcode"] = "\n".join(lines) + "\n"
    totals = totals_report(result)
    contents["pieces.json"] = json.dumps(pieces_json(result), indent=1) + "\n"
    contents["assembly.svg"] = assembly_svg(result)
    contents["report.txt"] = format_totals(totals)
    contents["report.json"] = json.dumps(totals, indent=2) + "\n"
    remove = list(ONE_PIECE_FILES)
    k = 1
    while (outdir / f"bed-{k}.gcode").exists():  # an earlier design's beds
        if f"bed-{k}.gcode" not in contents:
            remove.append(f"bed-{k}.gcode")
        k += 1
    if not with_gcode:
        remove += [f"{pc.name}/pattern.gcode" for pc in result.pieces]
    k = len(result.pieces) + 1
    while (outdir / f"piece-{k}").is_dir():  # an earlier design with more pieces
        remove += [f"piece-{k}/{n}" for n in PIECE_FILES]
        k += 1
    # Piece files first, pieces.json last: a reader that sees the new pieces.json sees its pieces.
    return publish_outputs(outdir, contents, remove, last=("pieces.json",))
