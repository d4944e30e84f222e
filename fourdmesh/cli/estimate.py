"""`fourdmesh estimate FILE.gcode`: print time and filament of any G-code, as the firmware plans it."""

from __future__ import annotations

import json
import sys

ORDER = 30


def register(sub) -> None:
    p = sub.add_parser(
        "estimate", help="estimate print time and filament of a G-code file",
        description="Estimate how long a G-code file takes on a printer profile, planning every move as "
                    "Marlin does (acceleration, junction deviation or jerk, look-ahead), and how much "
                    "filament it uses. Heating is estimated separately.",
    )
    p.add_argument("file", metavar="FILE.gcode", help="the G-code file")
    p.add_argument("--profile", default="stacker_s4", help="printer profile name or .yaml path (default: stacker_s4)")
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.set_defaults(func=run)


def run(args) -> int:
    from ..fabrication.estimate import estimate_file
    from ..fabrication.safety import open_gcode_text, safety_warnings
    from ..report import hms
    from ..fabrication.gcode import weight_g
    from ..profile import load_profile

    profile = load_profile(args.profile)
    est = estimate_file(args.file, profile)
    grams = weight_g(profile, est.filament_mm)
    # An estimate still answers; it says what print would refuse. The bytes, undecoded: the
    # estimate above has already refused a file that is not UTF-8.
    with open_gcode_text(args.file, binary=True) as fh:
        warnings = safety_warnings(fh, profile)
    for line in warnings:
        print(f"fourdmesh: warning: {args.file}: {line}", file=sys.stderr)
    if args.json:
        data = {"file": args.file, "profile": profile.name, **est.as_dict(), "weight_g": round(grams, 2),
                "warnings": warnings}
        print(json.dumps(data, indent=2))
        return 0
    print(f"file:      {args.file}")
    print(f"profile:   {profile.name}")
    print(f"time:      {hms(est.time_s)} printing ({est.time_s:.0f} s)")
    print(f"heat-up:   {hms(est.heat_up_s)} ({est.heat_waits} waits, estimated)")
    print(f"filament:  {est.filament_mm / 1000:.2f} m ({grams:.1f} g {profile.material.name})")
    print(f"moves:     {est.moves} ({est.extrude_mm / 1000:.2f} m extruding, {est.travel_mm / 1000:.2f} m travel)")
    print(f"layers:    {est.layers}")
    return 0
