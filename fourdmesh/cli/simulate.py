"""`fourdmesh simulate OUTDIR`: predict the morph of a designed pattern and load-test the result."""

from __future__ import annotations

import json

ORDER = 25


def register(sub) -> None:
    p = sub.add_parser(
        "simulate", help="predict the shape a designed pattern takes in hot water, and load-test it",
        description="Predict what the pattern in OUTDIR (a folder `fourdmesh design -o` wrote, or one piece "
                    "of it) becomes when triggered -- a rod model of its beams, joints and actuators solved "
                    "for static equilibrium -- compare it with the target surface after the best rigid fit, "
                    "and load-test the predicted shape as a linear space frame. Writes simulation.json, "
                    "predicted.obj, predicted.png and load_test.png into OUTDIR.",
    )
    p.add_argument("outdir", metavar="OUTDIR", help="the design folder (holds pattern.json)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--gravity", action="store_true",
                   help="add the part's weight in the bath (off by default: the paper's sugar water matches "
                        "PLA's density)")
    p.add_argument("--support", choices=("boundary", "corners", "lowest"), default="corners",
                   help="load test: the nodes held fixed (default: corners, as the paper's test)")
    p.add_argument("--load", type=float, default=10.0, metavar="N",
                   help="load test: total force in N along -Z (default: 10)")
    p.add_argument("--at", choices=("center", "top", "all"), default="center",
                   help="load test: where the force acts (default: center)")
    p.add_argument("--profile", default=None,
                   help="printer profile for the material (default: the one report.json names)")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..simulate.run import simulate_design_folder

    profile = None
    if args.profile:
        from ..profile import load_profile

        profile = load_profile(args.profile)
    res, written = simulate_design_folder(args.outdir, profile, gravity=args.gravity, support=args.support,
                                          load_n=args.load, at=args.at)
    summary = res.summary()
    if args.json:
        print(json.dumps({"outdir": str(args.outdir), **summary, "written": sorted(written)}, indent=2))
        return 0
    m = res.morph
    print(f"pattern:    {res.method}, {len(res.vertices_2d)} vertices, {len(res.edges)} beams "
          f"({len(res.model_elements)} rod elements)")
    state = "converged" if m.converged else "NOT converged (see simulation.json notes)"
    print(f"morph:      {state}, branch {m.branch}, {m.newton_iterations} Newton iterations, {m.time_s:.2f} s")
    if res.fit is not None:
        f = res.fit
        print(f"deviation:  mean {f.mean_mm:.2f} mm ({f.mean_pct:.2f} % of the {f.diagonal_mm:.0f} mm diagonal), "
              f"max {f.max_mm:.2f} mm ({f.max_pct:.2f} %){' [mirror image]' if f.mirrored else ''}")
    else:
        print("deviation:  no target in pattern.json (vertices_3d) to compare with")
    lt = res.load_test
    if lt is not None:
        print(f"load test:  {lt.total_load_n:g} N at {lt.at}, {lt.support} held ({len(lt.frame.supports)} nodes): "
              f"max displacement {lt.result.max_displacement_mm:.3f} mm, max stress "
              f"{lt.result.max_stress_mpa:.2f} MPa, safety factor {lt.safety_factor:.2f} "
              f"(strength {lt.strength_mpa:g} MPa)")
    for note in res.notes:
        print(f"note:       {note}")
    print(f"written:    {', '.join(sorted(written))}")
    return 0
