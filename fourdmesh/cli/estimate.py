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
    from ..report import hms
    from ..fabrication.gcode import weight_g
    from ..profile import load_profile

    profile = load_profile(args.profile)
    # An estimate still answers; it says what print would refuse.
    est, warnings = estimate_and_warnings(args.file, profile)
    grams = weight_g(profile, est.filament_mm)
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


def estimate_and_warnings(path, profile):
    """``estimate_file(path, profile)`` and ``safety_warnings`` of the file, from one reading and
    tokenising of it: each chunk the safety scan reads (:func:`scan_chunks`: every code's words)
    goes to the estimator (which ignores the codes it does not follow), then to the scan's tally,
    which takes the positions from the estimator's machine run. The same results as the two apart
    (tests/test_safety_vector.py)."""
    from ..fabrication.estimate import EstimateStream, file_errors
    from ..fabrication.safety import SafetyTally, open_gcode_text, scan_chunks

    stream, tally = EstimateStream(profile, source=str(path)), SafetyTally(profile)
    with file_errors(path):  # as estimate_file says them
        with open_gcode_text(path, binary=True) as fh:
            for chunk in scan_chunks(fh):
                tally.chunk(chunk, stream.chunk(chunk, share=True))  # one machine run for both
        est = stream.finish()
    return est, tally.warnings()
