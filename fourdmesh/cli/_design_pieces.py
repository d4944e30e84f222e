"""The summary and exit status of ``fourdmesh design`` for a design in pieces (fourdmesh.pieces.design)."""

from __future__ import annotations

import json



def report_pieces(result, args) -> int:
    from ..errors import UserError
    from ..pieces.outputs import totals_report, write_pieces

    from .design import beyond_bound_error, beyond_given_bound

    totals = totals_report(result)
    opts = result.options
    beyond = beyond_given_bound(opts, totals.get("fidelity") or {})
    written = write_pieces(result, args.outdir, gcode=(result.feasible and not beyond) or opts.allow_infeasible)
    if args.json:
        print(json.dumps({"report": totals, "outputs": {k: str(v) for k, v in written.items()}}, indent=2))
    else:
        print(f"{result.title}: {totals['pieces']} pieces ({totals['why_pieces'] or 'as asked'}), "
              f"{totals['joins']} joins, cut {totals['cut_length_mm']:.0f} mm")
        for p in totals["per_piece"]:
            s = p["size_mm"]
            print(f"  {p['name']}: {s['x']:.1f} x {s['y']:.1f} mm, {p['edges']} beams, "
                  f"{p['infeasible']} infeasible, {p['time']}")
        print(f"halves' lengths after triggering differ by at most {totals['join_mismatch_max_pct']:.4f} %")
        print(f"total print time {totals['estimate']['time']}, filament {totals['estimate']['filament_g']:.1f} g")
        print(f"wrote {len(written)} files into {args.outdir} (pieces.json, assembly.svg, report.txt, piece-N/)")
    bad = totals["feasibility"]["infeasible_count"]
    if bad and not result.options.allow_infeasible:
        raise UserError(f"{bad} edges of the pieces cannot reach their target (see each piece's report.txt); "
                        "no G-code written -- try more --pieces, a longer --edge-length, or --allow-infeasible")
    if beyond and not opts.allow_infeasible:
        raise beyond_bound_error(opts, totals["fidelity"], written["report.txt"])
    return 0
