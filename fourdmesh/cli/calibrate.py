"""`fourdmesh calibrate`: print coupons, record their measurements, show the fitted curves."""

from __future__ import annotations

import contextlib
import math
import sys

from .. import calibration as cal
from ..errors import UserError
from ..profile import load_profile
from ._types import baud_rate

ORDER = 70


def _common(p) -> None:
    p.add_argument("--profile", default="stacker_s4", help="printer profile name or .yaml path (default stacker_s4)")
    p.add_argument("--material", default=None, help="material name (default: the profile's, e.g. pla)")
    p.add_argument("--calibration", metavar="FILE", default=None,
                   help=f"calibration file (default: ${cal.ENV_CALIBRATION}, else the user data folder's "
                        f"<profile>-<material>.yaml)")


def _output(p) -> None:
    p.add_argument("--copies", type=int, default=3, help="copies of each coupon (default 3, as the paper)")
    p.add_argument("--length", type=float, default=60.0, dest="length_mm", help="coupon length, mm (default 60)")
    p.add_argument("--width", type=float, default=7.3, dest="width_mm", help="coupon width, mm (default 7.3)")
    p.add_argument("--height", type=float, default=4.0, dest="height_mm", help="coupon height, mm (default 4)")
    p.add_argument("--passive-end", type=float, default=12.0, dest="passive_end_mm",
                   help="length of each passive end block, mm (default 12)")
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("-o", "--output", metavar="FILE", help="write the coupon G-code here")
    where.add_argument("--port", help="print the coupons straight away: a device (/dev/ttyUSB0), "
                                      "socket://host:port, or 'fake' (a simulated printer)")
    p.add_argument("--baud", type=baud_rate, default=None, help="with --port: baud rate (default: the profile's)")


def register(sub) -> None:
    p = sub.add_parser("calibrate", help="print calibration coupons, record measurements, show the curves",
                       description="Calibrate the shrinkage and bending curves of your printer and material "
                                   "(4DMesh paper, Figures 5 and 13): print coupons, measure them after "
                                   "triggering, record the values; every later design uses the fits.")
    verbs = p.add_subparsers(dest="calibrate_verb", metavar="ACTION", parser_class=type(p))
    verbs.required = True

    s = verbs.add_parser("shrinkage", help="coupons for shrinkage ratio vs layer thickness",
                         description="Shrinkage coupons: passive ends, an actuator of parallel lines, one row "
                                     "per layer thickness, all in one print.")
    _common(s)
    s.add_argument("--layer-heights", default="0.1,0.15,0.2,0.25,0.3", type=_floats,
                   help="actuator layer thicknesses to test, mm (default 0.1,0.15,0.2,0.25,0.3)")
    _output(s)
    s.set_defaults(func=run_coupons, kind="shrinkage")

    b = verbs.add_parser("bending", help="coupons for bending per mm vs actuator layers",
                         description="Bending coupons: constraint layers over N actuator layers, one row per N.")
    _common(b)
    b.add_argument("--actuator-layers", default="2,4,6,8,10", type=_ints,
                   help="actuator layer counts to test (default 2,4,6,8,10)")
    b.add_argument("--layer-height", type=float, default=None, dest="layer_height_mm",
                   help="layer height of the coupons, mm (default: the profile's)")
    _output(b)
    b.set_defaults(func=run_coupons, kind="bending")

    r = verbs.add_parser("record", help="type in the measured coupons (asks for each one)",
                         description="Record measurements of the latest coupon set: asks for each coupon in "
                                     "turn, or takes C1=46.8 C2=... as arguments. Shrinkage: final length in mm; "
                                     "bending: angle in degrees, or chord,height in mm.")
    r.add_argument("kind", choices=cal.KINDS)
    _common(r)
    r.add_argument("values", nargs="*", metavar="C1=VALUE", help="measurements for scripts (else asked for)")
    r.add_argument("--tui", action="store_true",
                   help="type the measurements into a full-screen table that checks them and redraws the fit")
    r.set_defaults(func=run_record)

    w = verbs.add_parser("show", help="measurements, fitted curves and the parameters designs use",
                         description="Print every measurement session, the fitted curves with their quality "
                                     "and the parameters each method will use; optionally plot them.")
    _common(w)
    w.add_argument("--plot", metavar="PNG", default=None, help="also draw both curves into this PNG")
    w.set_defaults(func=run_show)


def _items(text: str) -> list[str]:
    items = [v.strip() for v in text.split(",")]
    # An empty item is a typo ("0.1,,0.2"), not a value to skip; an empty list is refused downstream.
    return [] if items == [""] else [v or "<empty>" for v in items]


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in _items(text)]
    except ValueError:
        raise UserError(f"{text!r}: give comma-separated numbers, e.g. 0.1,0.15,0.2") from None


def _ints(text: str) -> list[int]:
    try:
        return [int(v) for v in _items(text)]
    except ValueError:
        raise UserError(f"{text!r}: give comma-separated whole numbers, e.g. 2,4,6") from None


@contextlib.contextmanager
def _writing(path, flag: str):
    """An output that cannot be written (its folder is a file, it is a folder, no permission) is the user's to fix."""
    try:
        yield
    except OSError as exc:
        from pathlib import Path

        blocker = next((p for p in Path(path).parents if p.exists() and not p.is_dir()), None)
        why = f"{blocker} is a file, not a folder" if blocker else (exc.strerror or str(exc)).lower()
        raise UserError(f"{path}: cannot write it ({why}); give {flag} a file in a writable folder") from None


def run_coupons(args) -> int:
    profile = load_profile(args.profile)
    geometry = dict(copies=args.copies, length_mm=args.length_mm, width_mm=args.width_mm,
                    height_mm=args.height_mm, passive_end_mm=args.passive_end_mm)
    if args.kind == "shrinkage":
        patterns, coupon_set = cal.shrinkage_coupons(profile, layer_heights=args.layer_heights, **geometry)
    else:
        patterns, coupon_set = cal.bending_coupons(profile, actuator_layers=args.actuator_layers,
                                                   layer_height_mm=args.layer_height_mm, **geometry)
    if args.port:
        from ..fsutil import state_dir

        gcode_path = state_dir() / f"calibration-{args.kind}-coupons.gcode"
    else:
        gcode_path = args.output
    # A calibration file that cannot take the coupon set is refused before any G-code is written:
    # coupons whose set is not recorded could never be measured.
    cal.open_for_update(profile, args.material, args.calibration)
    with _writing(gcode_path, "-o FILE"):
        summary, shift = cal.write_coupons(gcode_path, patterns, coupon_set, profile)
    cal_path = cal.add_coupon_session(profile, coupon_set, path=args.calibration, material=args.material)
    print(cal.coupon_map_text(coupon_set, shift))
    size = " x ".join(f"{v:.1f}" for v in summary.size_mm)
    print(f"wrote {gcode_path}: {len(coupon_set.coupons)} coupons in one print, {size} mm, "
          f"about {summary.time_s / 60:.0f} min, {summary.weight_g:.1f} g")
    trigger = profile.trigger
    print(f"coupon set recorded in {cal_path}; trigger the coupons ({trigger.water_temp_c:g} C water for "
          f"{trigger.time_min:g} min), let them cool flat, then run `fourdmesh calibrate record {args.kind}`")
    if args.port:
        return _print_now(gcode_path, args)
    return 0


def _print_now(gcode_path, args) -> int:
    """Stream the coupons as `fourdmesh print` does (the same session: checks, journal, Ctrl-C pauses and asks)."""
    from .printing import print_command

    return print_command(gcode_path, port=args.port, profile=args.profile, baud=args.baud)


def run_record(args) -> int:
    if args.tui:
        from .tui import run_record_tui  # the same record_target / parse_measurement / Recorder

        return run_record_tui(args)
    profile = load_profile(args.profile)
    target = cal.record_target(profile, args.kind, path=args.calibration, material=args.material)
    print(f"recording {args.kind} measurements of {target.description}")
    if args.values:
        measurements = cal.parse_assignments(target.coupon_set, args.values)
        target.refuse_stored(measurements)
        done = cal.store_values(profile, args.kind, target.coupon_set, measurements,
                                number=target.session_number, path=args.calibration, material=args.material)
        report_recorded(profile, args, done, len(measurements))
        return 0
    recorder = cal.Recorder.for_target(profile, args.kind, target, path=args.calibration, material=args.material)
    try:
        stopped = _ask(recorder, target.to_ask())
    except KeyboardInterrupt:
        stopped, status = "interrupted (Ctrl-C)", 130
    else:
        status = 0
    if stopped:
        print(f"\n{stopped}: {recorder.summary()}" if recorder.last else f"\n{stopped}: nothing stored")
        if recorder.last and recorder.last.session.status == "open":
            print(f"run `fourdmesh calibrate record {args.kind}` again to continue with the rest")
    elif recorder.last:
        print(recorder.summary())
    else:
        print("nothing to ask: every coupon of this set is stored")
    if recorder.last:
        for line in in_use_lines(profile, args):
            print(line)
    return status


def report_recorded(profile, args, done: cal.Recorded, count: int) -> None:
    """What `record` says after storing (the prompt and the --tui table alike): where, and what designs use now."""
    how = "added to" if done.added_to_existing else "stored as"
    print(f"{count} measurements {how} session {done.session_number} of {done.path}")
    if done.session is not None:
        print(cal.session_state(done.session, done.session_number))
    for line in in_use_lines(profile, args):
        print(line)


def in_use_lines(profile, args) -> list[str]:
    """The parameter the designs of ``args.kind`` now use, and the fit's warnings."""
    if args.kind == "shrinkage":
        choice = cal.shrinkage_choice(profile, path=args.calibration, material=args.material)
        lines = [f"shrinkage method now uses {choice.layer_height_mm:g} mm layers, alpha {choice.alpha:.3f} "
                 f"+- {choice.alpha_sigma:.3f}"]
        warnings = choice.warnings
    else:
        curve = cal.bending_curve(profile, path=args.calibration, material=args.material)
        lines = ["bending method now uses (actuator layers: deg/mm) "
                 + ", ".join(f"{k}: {math.degrees(t):.3f}" for k, t in curve.points)]
        warnings = curve.warnings
    return lines + [f"WARNING: {w}" for w in warnings]


def _ask(recorder: cal.Recorder, coupons) -> str | None:
    """Ask for each coupon in turn, storing each accepted value at once; why it stopped, or None.

    A bad value is explained and asked again, never stored. Each stored value is acknowledged
    on its own line after it is in the file, so whatever ends this (Ctrl-D, Ctrl-C, a closed
    terminal, a kill) keeps every acknowledged value.
    """
    print("Each value is stored as soon as it is accepted. Enter skips a coupon (lost or broken); "
          "q stops (run `calibrate record` again for the rest).", flush=True)
    echo = not sys.stdin.isatty()  # piped answers: show them so the transcript reads as a dialogue
    for coupon in coupons:
        while True:
            sys.stdout.write(cal.prompt_for(coupon))
            sys.stdout.flush()
            line = sys.stdin.readline()
            if not line:
                return f"input ended at {coupon.id}"
            if echo:
                print(line.strip())
            if line.strip().lower() in ("q", "quit"):
                return f"stopped at {coupon.id}"
            try:
                m = cal.parse_measurement(coupon, line) if line.strip() else None
            except UserError as exc:
                print(f"  not stored: {exc}; try again", flush=True)
                continue
            try:
                recorder.store(coupon.id, m) if m else recorder.skip(coupon.id)
            except UserError as exc:  # e.g. another recording stored this coupon meanwhile
                print(f"  not stored: {exc}", flush=True)
                break
            what = cal.measurement_text(coupon, m) if m else "skipped (lost or broken)"
            print(f"  stored: {coupon.id} {what}", flush=True)
            break
    return None


def run_show(args) -> int:
    profile = load_profile(args.profile)
    print(cal.calibration_report(profile, path=args.calibration, material=args.material))
    if args.plot:
        with _writing(args.plot, "--plot PNG"):
            png = cal.plot_calibration(args.plot, profile, path=args.calibration, material=args.material)
        print(f"wrote {png}")
    return 0
