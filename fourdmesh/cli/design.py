"""`fourdmesh design`: a surface in, G-code, pattern.json, preview.svg and a report out.

Exit status 2 for bad input (nothing written) and for a pattern with infeasible edges
unless ``--allow-infeasible``: then the report, pattern.json and the preview are written so
that the user can see which edges fail and by how much, but not the G-code. With ``--port``
the written G-code is printed at once (:mod:`fourdmesh.cli._design_print`).
"""

from __future__ import annotations

import json
import sys

ORDER = 20

BAR_WIDTH = 24


def register(sub) -> None:
    p = sub.add_parser(
        "design", help="turn a surface into a printable flat pattern (G-code + preview + report)",
        description="Flatten a target surface into a 4DMesh pattern (shrinkage or bending method) and write "
                    "pattern.gcode, pattern.json, preview.svg, report.txt and report.json into OUTDIR.")
    p.add_argument("surface", metavar="SURFACE",
                   help="mesh file (STL, OBJ, PLY, OFF, GLB), CAD surface (STEP, IGES, Rhino 3DM: the [cad] "
                        "extra) or a built-in sample such as sample:leaf")
    p.add_argument("--method", choices=["shrinkage", "bending"], default="shrinkage")
    p.add_argument("--profile", default="stacker_s4", help="printer profile name or .yaml path")
    p.add_argument("--calibration", metavar="FILE", help="calibration file (default: the profile's, if any)")
    p.add_argument("--material", help="material of the calibration (default: the profile's)")
    size = p.add_mutually_exclusive_group()
    size.add_argument("--edge-length", type=float, metavar="MM",
                      help="shrinkage: target beam length (default: the finest at which every actuator fits, "
                           "within --max-deviation)")
    size.add_argument("--faces", type=int, metavar="N", help="shrinkage: target triangle count")
    p.add_argument("--net-spacing", type=float, metavar="MM",
                   help="bending: Chebyshev net spacing (default: the finest at which every beam's actuator "
                        "room holds its bend, within --max-deviation)")
    p.add_argument("--beam-width", type=float, default=7.3, metavar="MM", help="beam width (default 7.3, the paper's)")
    p.add_argument("--beam-height", type=float, default=4.0, metavar="MM",
                   help="beam height = part thickness (default 4.0, the paper's)")
    p.add_argument("--units", choices=["mm", "cm", "m", "in"], default="mm",
                   help="units of the mesh file (STEP, IGES and 3DM files carry their own)")
    p.add_argument("--allow-infeasible", action="store_true",
                   help="write the G-code even when some edges cannot reach their target, or a given length "
                        "strays beyond a given --max-deviation (without it such a design exits 2 and writes "
                        "only the report, pattern.json and preview.svg)")
    p.add_argument("--max-deviation", metavar="MM|PCT%",
                   help="fidelity bound: the most the beams may stray from the surface, in mm (3.5) or in %% of "
                        "its bounding-box diagonal (2%%); default 2%% (shrinkage: Hausdorff to the triangle mesh), "
                        "15%% (bending: farthest surface point from a beam). The beam-length search keeps within it")
    p.add_argument("--no-simulate", dest="simulate", action="store_false",
                   help="skip the prediction of the triggered shape (simulation.json, predicted.obj and the "
                        "predicted deviation in the report); `fourdmesh simulate OUTDIR` runs it later")
    p.add_argument("--allow-extrapolation", action="store_true",
                   help="use calibration curves beyond their measured range")
    p.add_argument("--pieces", type=int, metavar="N",
                   help="cut the surface into N pieces (default: one, or the fewest that fit the bed)")
    p.add_argument("--max-piece", metavar="WxH", help="largest flat piece in mm, e.g. 300x200 (cut into pieces "
                                                     "that each fit it)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    from ._design_print import add_arguments as add_print_arguments  # --port, --baud, --fake-args, --tui

    add_print_arguments(p)
    p.add_argument("-o", "--outdir", required=True, metavar="OUTDIR",
                   help="folder for pattern.gcode, pattern.json, preview.svg, report.txt, report.json")
    p.set_defaults(func=run)


class ProgressBar:
    """One line on stderr redrawn per stage; silent when stderr is not a terminal."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.live = self.stream.isatty()
        self.drawn = False  # a bar is on the line (end it before an error message)

    def __call__(self, stage: str, index: int, total: int) -> None:
        if not self.live:
            return
        filled = round(BAR_WIDTH * index / max(total, 1))
        label = "done" if stage == "done" else f"{stage}..."
        self.stream.write(f"\r[{'#' * filled}{'.' * (BAR_WIDTH - filled)}] {index}/{total} {label:<16}")
        self.drawn = stage != "done"
        if stage == "done":
            self.stream.write("\r" + " " * (BAR_WIDTH + 30) + "\r")
        self.stream.flush()

    def close(self) -> None:
        if self.drawn:
            self.stream.write("\n")
            self.drawn = False


def run(args) -> int:
    from ..design import DesignOptions, check_outdir, write_outputs
    from ..errors import UserError
    from ..profile import load_profile

    profile = load_profile(args.profile)
    options = DesignOptions(method=args.method, edge_length_mm=args.edge_length, faces=args.faces,
                            net_spacing_mm=args.net_spacing, beam_width_mm=args.beam_width,
                            beam_height_mm=args.beam_height, units=args.units,
                            allow_infeasible=args.allow_infeasible, calibration=args.calibration,
                            material=args.material, allow_extrapolation=args.allow_extrapolation,
                            max_deviation=args.max_deviation, simulate=args.simulate)
    check_outdir(args.outdir)
    from ._design_print import check_port_option, print_design

    ports = check_port_option(args)  # before the slow design, without opening it (see _design_print)
    bar = ProgressBar()
    try:
        from ..pieces.design import design as design_in_pieces

        result = design_in_pieces(args.surface, options, profile, pieces=getattr(args, "pieces", None),
                                  max_piece=getattr(args, "max_piece", None), progress=bar)
    finally:
        bar.close()
    if hasattr(result, "pieces"):
        from ._design_pieces import report_pieces

        status = report_pieces(result, args)  # infeasible pieces raise here: then no port is opened
        if ports:
            from ._design_print import print_pieces

            return print_pieces(args.outdir, ports, args, profile)
        return status
    report = result.report()
    fid = report.get("fidelity") or {}
    beyond = beyond_given_bound(options, fid)
    written = write_outputs(result, args.outdir,
                            gcode=(result.feasible and not beyond) or options.allow_infeasible)
    if args.json:
        # With --port the print's events follow as JSON lines: the report is then the first line.
        print(json.dumps({"report": report, "outputs": {k: str(v) for k, v in written.items()}},
                         indent=None if ports else 2))
    else:
        print_summary(report, written)
    if not result.feasible and not options.allow_infeasible:
        n = report["feasibility"]["infeasible_count"]
        longer = ("a larger --net-spacing" if options.method == "bending"
                  else "fewer --faces" if options.faces is not None else "a longer --edge-length")
        raise UserError(f"{n} of {report['counts']['edges']} edges cannot reach their target (see "
                        f"{written['report.txt']} and preview.svg); no G-code written -- try {longer} "
                        "(joints take a fixed length at each beam end), a narrower --beam-width, "
                        "or --allow-infeasible")
    if beyond and not options.allow_infeasible:
        raise beyond_bound_error(options, fid, written["report.txt"])
    if ports:  # only a design whose G-code was written gets here: a refused one opens no port
        return print_design(written["pattern.gcode"], ports, args, profile)
    return 0


def beyond_given_bound(options, fid: dict) -> bool:
    """A length the user gave that strays beyond the bound the user gave: the two asks conflict, and
    printing would make a part that does not become the surface they asked for."""
    return (options.max_deviation is not None and bool(fid) and fid.get("bound_mm") is not None
            and fid["max_mm"] > fid["bound_mm"])


def beyond_bound_error(options, fid: dict, report_path):
    from ..errors import UserError

    finer = ("a smaller --net-spacing" if options.method == "bending"
             else "more --faces" if options.faces is not None else "a shorter --edge-length")
    return UserError(f"the beams stray {fid['max_mm']:.2f} mm from the surface, beyond --max-deviation "
                     f"{fid['bound_mm']:.2f} mm (see {report_path}); no G-code written -- try {finer}, "
                     "leave the length out to let the search choose it, or --allow-infeasible")


def print_summary(report: dict, written: dict) -> None:
    c, s, e, par = report["counts"], report["size_mm"], report["estimate"], report["parameters"]
    what = (f"alpha {par['alpha']:.3f}" if report["method"] == "shrinkage"
            else f"theta {par['theta_deg_per_mm']:.3f} deg/mm, {par['actuator_layers']} actuator layers")
    cal = "calibrated" if par["calibrated"] else "NOT calibrated: documented defaults"
    print(f"{report['title']}: {c['edges']} beams, {c['joints']} joints, "
          f"{s['x']:.1f} x {s['y']:.1f} x {s['z']:.2f} mm")
    print(f"print time {e['time']}, filament {e['filament_mm'] / 1000:.2f} m ({e['filament_g']:.1f} g)")
    print(f"{what} at {par['layer_height_mm']:g} mm layers ({cal})")
    bad = report["feasibility"]["infeasible_count"]
    print("all edges feasible" if not bad else f"{bad} INFEASIBLE edges (listed in report.txt)")
    fid = report.get("fidelity")
    if fid:  # every design says how far its beams are from the surface, loudest when beyond the bound
        beyond = fid.get("bound_mm") is not None and fid["max_mm"] > fid["bound_mm"]
        print(f"beams {fid['max_mm']:.2f} mm ({fid['max_pct_of_diagonal']:.2f} % of the diagonal) from the surface"
              + (f" -- BEYOND --max-deviation {fid['bound_mm']:.2f} mm" if beyond else
                 f" (bound {fid['bound_mm']:.2f} mm)" if fid.get("bound_mm") is not None else ""))
    for name, path in written.items():
        print(f"wrote {path}")
