"""Calibration: coupons, measured results, monotone curve fits, and what the designs use.

The 4DMesh paper calibrates two curves per printer and material and warns that they differ
from machine to machine (``seed`` paper, Figures 5 and 13):

* shrinkage ratio alpha (final / initial length of an actuator block) versus the actuator's
  layer thickness -- the shrinkage method prints at the thickness with the smallest alpha;
* bending performance theta (radians of bend per mm of bi-component length) versus the number
  of actuator layers under the constraint layers -- the bending method picks the layer count
  that reaches the mesh's largest bend and varies the bi-component length.

The work is in three modules this one re-exports (callers import ``fourdmesh.calibrate``):
:mod:`~fourdmesh.calibration_data` (the file's model, the checks of a measurement, load and
save), :mod:`~fourdmesh.calibration_coupons` (coupon patterns, bed map, G-code) and
:mod:`~fourdmesh.calibration_fit` (monotone fits). Here: the fits of a calibration file, what
the designs use, recording, the report and the plot. The flow::

    shrinkage_coupons / bending_coupons -> (Patterns, CouponSet) -> coupon_toolpaths -> G-code
    CouponSet + typed values -> parse_measurement -> record_measurements -> calibration YAML
    calibration YAML -> load_calibration -> shrinkage_fit / bending_fit -> CurveFit
    CurveFit -> shrinkage_choice / bending_curve -> the design pipeline

One YAML file per printer and material lives in ``fsutil.data_dir() / "calibration"``; every
session (the coupon set that was printed, when, and what was measured) is kept, re-calibrating
appends a session, and the fits use the most recent measured session of each kind.
"""

from __future__ import annotations

import datetime as dt
import math
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Iterable, Mapping

import numpy as np
from pydantic import ValidationError

from . import defaults
from .calibration_coupons import (  # re-exported: the names callers know as fourdmesh.calibrate.*
    GAP_X_MM, GAP_Y_MM, dot_size_mm, coupon_patterns, shrinkage_coupons, bending_coupons, coupon_map_text,
    coupon_toolpaths, write_coupons, coupon_bed_rect,
)
from .calibration_data import (  # re-exported: the names callers know as fourdmesh.calibrate.*
    ENV_CALIBRATION, Kind, KINDS, ALPHA_MIN_PLAUSIBLE, ARC_GROWTH_TOLERANCE, LENGTH_RESOLUTION_MM,
    ANGLE_RESOLUTION_DEG, DEFAULT_SOURCE, CouponSpec, CouponSet, Coupon, Measurement, Session,
    CalibrationFile, profile_stem, material_key, calibration_path, _explicit, _describe, load_calibration,
    calibration_to_yaml, save_calibration, _open_for_update, _check_owner, _now, alpha_of, arc_angle_deg,
    arc_length_mm, bend_angle_deg, theta_of, check_measurement, parse_measurement, validate_measurement,
    prompt_for, parse_assignments,
)
from .calibration_fit import (  # re-exported: the names callers know as fourdmesh.calibrate.*
    CurvePoint, CurveFit, x_label, _pava, _pooled_std, fit_curve,
)
from .errors import UserError
from .fsutil import atomic_writer


def _latest_measured(cal: CalibrationFile | None, kind: str) -> tuple[int, Session] | None:
    if cal is None:
        return None
    for index in range(len(cal.sessions) - 1, -1, -1):
        if cal.sessions[index].kind == kind and cal.sessions[index].measurements:
            return index, cal.sessions[index]
    return None


def _session_label(path, index: int, session: Session) -> str:
    when = session.measured.date().isoformat() if session.measured else "undated"
    return f"calibration {path} (session {index + 1}, measured {when}, {len(session.measurements)} coupons)"


def shrinkage_fit(cal: CalibrationFile | None, *, path="") -> CurveFit | None:
    """alpha versus layer thickness from the latest measured shrinkage session, or None."""
    found = _latest_measured(cal, "shrinkage")
    if found is None:
        return None
    index, session = found
    samples: dict[float, list[float]] = {}
    for cid, m in session.measurements.items():
        coupon = session.coupon_set.coupon(cid)
        samples.setdefault(coupon.x, []).append(alpha_of(coupon, m.final_length_mm))
    resolution = LENGTH_RESOLUTION_MM / session.coupon_set.actuator_length_mm
    return fit_curve(samples, quantity="alpha", x_name="layer_height_mm", expect_increasing=True,
                     resolution=resolution, source=_session_label(path, index, session))


def bending_fit(cal: CalibrationFile | None, *, path="") -> tuple[CurveFit, float] | None:
    """(theta versus actuator layers, the coupons' layer height) from the latest bending session."""
    found = _latest_measured(cal, "bending")
    if found is None:
        return None
    index, session = found
    samples: dict[float, list[float]] = {}
    for cid, m in session.measurements.items():
        coupon = session.coupon_set.coupon(cid)
        samples.setdefault(coupon.x, []).append(theta_of(coupon, m))
    layer_height = next(iter(session.coupon_set.coupons.values())).layer_height_mm
    resolution = math.radians(ANGLE_RESOLUTION_DEG) / session.coupon_set.actuator_length_mm
    fit = fit_curve(samples, quantity="theta_rad_per_mm", x_name="actuator_layers", expect_increasing=True,
                    resolution=resolution, source=_session_label(path, index, session))
    return fit, layer_height


def default_shrinkage_fit() -> CurveFit:
    pts = sorted(defaults.DEFAULT_SHRINKAGE_RATIO.items())
    return CurveFit("alpha", "layer_height_mm", tuple(CurvePoint(x, y, 0.0, 0, y, 0.0) for x, y in pts),
                    True, 0.0, (), DEFAULT_SOURCE.format(fig=5))


def default_bending_fit() -> CurveFit:
    pts = sorted(defaults.DEFAULT_BENDING_RAD_PER_MM.items())
    return CurveFit("theta_rad_per_mm", "actuator_layers",
                    tuple(CurvePoint(float(x), y, 0.0, 0, y, 0.0) for x, y in pts), True, 0.0, (),
                    DEFAULT_SOURCE.format(fig=13))


# -- what the designs use ----------------------------------------------------------------


@dataclass(frozen=True)
class ShrinkageChoice:
    """The shrinkage method's printing parameter: a layer thickness and its alpha."""

    layer_height_mm: float
    alpha: float
    source: str
    calibrated: bool
    alpha_sigma: float = 0.0  # uncertainty of alpha (0 for the defaults)
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class BendingCurve:
    """theta (rad per mm of bi-component length) at each calibrated actuator layer count."""

    points: tuple[tuple[int, float], ...]
    layer_height_mm: float
    source: str
    calibrated: bool
    sigma: tuple[float, ...] = ()  # uncertainty of each point's theta
    warnings: tuple[str, ...] = ()


def _read_if_any(profile, material, path) -> tuple[Path, CalibrationFile | None]:
    """The calibration in force; None when there is none. An explicit path must exist."""
    cal_path = calibration_path(profile, material=material, path=path)
    if not cal_path.exists() and not _explicit(path):
        return cal_path, None
    cal = load_calibration(cal_path)
    _check_owner(cal_path, cal, profile, material)
    return cal_path, cal


def shrinkage_choice(profile, *, path=None, material=None, allow_extrapolation: bool = False,
                     layer_height_mm: float | None = None) -> ShrinkageChoice:
    """The layer thickness with the smallest shrinkage ratio and its alpha (the paper's choice).

    ``layer_height_mm`` asks for alpha at that thickness instead; outside the measured range
    it is refused unless ``allow_extrapolation``. Without a calibration: the documented
    defaults, ``calibrated=False``.
    """
    cal_path, cal = _read_if_any(profile, material, path)
    fit = shrinkage_fit(cal, path=cal_path)
    calibrated = fit is not None
    if fit is None:
        fit = default_shrinkage_fit()
        why = "no calibration file" if cal is None else f"no shrinkage measurements in {cal_path}"
        source = f"uncalibrated ({why}): documented defaults of {fit.source}; run `fourdmesh calibrate shrinkage`"
    else:
        source = fit.source
    if layer_height_mm is None:
        best = min(fit.points, key=lambda p: (p.fitted, p.mean, -p.x))
        x, alpha, sigma = best.x, best.fitted, best.sigma
    else:
        x = float(layer_height_mm)
        alpha, sigma = fit.value(x, allow_extrapolation=allow_extrapolation), fit.sigma_at(x)
        lo, hi = fit.x_range
        if not lo - 1e-9 <= x <= hi + 1e-9:
            source += f"; alpha EXTRAPOLATED to {x:g} mm beyond the measured {lo:g}-{hi:g} mm"
    if not 0 < alpha < 1:
        raise UserError(f"shrinkage ratio {alpha:.3f} at {x:g} mm layers is not between 0 and 1 "
                        f"({source}); recalibrate")
    return ShrinkageChoice(layer_height_mm=x, alpha=float(alpha), source=source, calibrated=calibrated,
                           alpha_sigma=float(sigma), warnings=fit.warnings)


def bending_curve(profile, *, path=None, material=None) -> BendingCurve:
    """The bending performance curve the bending method picks its layer count from.

    Calibrated: the monotone fit's values at the measured layer counts, so a larger count
    never bends less. Without a calibration: the documented defaults, ``calibrated=False``.
    """
    cal_path, cal = _read_if_any(profile, material, path)
    found = bending_fit(cal, path=cal_path)
    if found is None:
        fit = default_bending_fit()
        why = "no calibration file" if cal is None else f"no bending measurements in {cal_path}"
        return BendingCurve(points=tuple((int(p.x), p.fitted) for p in fit.points),
                            layer_height_mm=defaults.DEFAULT_BENDING_LAYER_HEIGHT_MM,
                            source=f"uncalibrated ({why}): documented defaults of {fit.source}; "
                                   f"run `fourdmesh calibrate bending`",
                            calibrated=False, sigma=tuple(0.0 for _ in fit.points))
    fit, layer_height = found
    return BendingCurve(points=tuple((int(p.x), float(p.fitted)) for p in fit.points),
                        layer_height_mm=layer_height, source=fit.source, calibrated=True,
                        sigma=tuple(p.sigma for p in fit.points), warnings=fit.warnings)


# -- recording ---------------------------------------------------------------------------


def add_coupon_session(profile, coupon_set: CouponSet, *, path=None, material=None,
                       now: dt.datetime | None = None) -> Path:
    """Remember a coupon set that was just made, so `record` knows what it measures."""
    cal_path, cal = _open_for_update(profile, material, path)
    session = Session(kind=coupon_set.kind, printed=now or _now(), coupon_set=coupon_set)
    return save_calibration(cal_path, cal.model_copy(update={"sessions": [*cal.sessions, session]}))


@dataclass(frozen=True)
class RecordTarget:
    """What `calibrate record` measures: a coupon set, and what of it is already measured."""

    coupon_set: CouponSet
    description: str
    # What a partly measured session already holds: kept as stored, not asked again, but part
    # of the curve a screen draws while the rest is typed.
    stored: Mapping[str, Measurement] = field(default_factory=dict)

    @property
    def measured(self) -> frozenset[str]:
        return frozenset(self.stored)

    def to_ask(self) -> list[Coupon]:
        return [c for c in self.coupon_set.ordered() if c.id not in self.measured]

    def refuse_stored(self, coupon_ids: Iterable[str]) -> None:
        """A value for a coupon this session already holds is refused, not turned into a new session.

        Storing it would start a session of just the re-typed coupons, and the fits follow the
        newest session: one corrected value would silently replace every other measurement.
        """
        again = [cid for cid in coupon_ids if cid in self.stored]
        if again:
            cid = again[0]
            held = measurement_text(self.coupon_set.coupon(cid), self.stored[cid]).split(" -> ")[0]
            left = ", ".join(c.id for c in self.to_ask()) or "none"
            raise UserError(f"{cid}: already stored in this session ({held}); values are never replaced. "
                            f"Give only the coupons not yet measured ({left}), or print a new coupon set "
                            f"to measure again; nothing stored")


def record_target(profile, kind: str, *, path=None, material=None) -> RecordTarget:
    """The latest coupon set of ``kind`` (made by `calibrate shrinkage|bending`), else the default set."""
    if kind not in KINDS:
        raise UserError(f"calibrate record: {kind!r} is not one of {', '.join(KINDS)}")
    cal_path = calibration_path(profile, material=material, path=path)
    cal = load_calibration(cal_path) if cal_path.exists() else None
    sessions = [s for s in (cal.sessions if cal else []) if s.kind == kind]
    if not sessions:
        make = shrinkage_coupons if kind == "shrinkage" else bending_coupons
        return RecordTarget(make(profile)[1], f"the default {kind} coupon set (none made yet in {cal_path})")
    latest = sessions[-1]
    done, total = len(latest.measurements), len(latest.coupon_set.coupons)
    if done == 0:
        state = "printed, not yet measured"
    elif done < total:
        state = f"{done} of {total} coupons measured; asking for the rest"
        return RecordTarget(latest.coupon_set, f"the latest {kind} coupon set in {cal_path} ({state})",
                            MappingProxyType(dict(latest.measurements)))
    else:
        state = "all measured before; measuring again makes a new session"
    return RecordTarget(latest.coupon_set, f"the latest {kind} coupon set in {cal_path} ({state})")


@dataclass(frozen=True)
class Recorded:
    path: Path
    session_number: int  # 1-based, as `calibrate show` numbers them
    added_to_existing: bool


def record_measurements(profile, kind: str, measurements: dict[str, Measurement], *, coupon_set: CouponSet,
                        path=None, material=None, now: dt.datetime | None = None) -> Recorded:
    """Store measurements of ``coupon_set``; nothing already stored is ever replaced.

    They complete the latest session of that set when it lacks exactly those coupons
    (coupons just made, or a measurement stopped half-way); otherwise -- measuring coupons
    again -- they start a new session, and the fits follow the newest session.
    """
    if not measurements:
        raise UserError("no measurements given; nothing stored")
    cal_path, cal = _open_for_update(profile, material, path)
    sessions = list(cal.sessions)
    latest = next((i for i in range(len(sessions) - 1, -1, -1) if sessions[i].kind == kind), None)
    stamp = now or _now()
    try:
        if (latest is not None and sessions[latest].coupon_set == coupon_set
                and not set(sessions[latest].measurements) & set(measurements)):
            old = sessions[latest]
            merged = {**old.measurements, **measurements}
            sessions[latest] = Session.model_validate({**old.model_dump(), "measurements": merged,
                                                       "measured": stamp})
            index, added = latest, True
        else:
            sessions.append(Session(kind=kind, coupon_set=coupon_set, measurements=dict(measurements),
                                    measured=stamp))
            index, added = len(sessions) - 1, False
    except ValidationError as exc:
        raise UserError(f"measurements: {_describe(exc)}; nothing stored") from None
    saved = save_calibration(cal_path, cal.model_copy(update={"sessions": sessions}))
    return Recorded(saved, index + 1, added)


# -- the report ----------------------------------------------------------------------------


def measurement_text(coupon: Coupon, m: Measurement) -> str:
    """One stored measurement as typed, and what it means (alpha, or bend and theta)."""
    if coupon.kind == "shrinkage":
        return f"{m.final_length_mm:g} mm -> alpha {alpha_of(coupon, m.final_length_mm):.3f}"
    given = f"{m.angle_deg:g} deg" if m.angle_deg is not None else f"chord {m.chord_mm:g}, height {m.height_mm:g} mm"
    return f"{given} -> {bend_angle_deg(m):.1f} deg, theta {theta_of(coupon, m):.5f} rad/mm"


def sessions_text(cal: CalibrationFile) -> list[str]:
    lines = []
    for index, s in enumerate(cal.sessions):
        printed = s.printed.isoformat() if s.printed else "-"
        measured = s.measured.isoformat() if s.measured else "not yet measured"
        lines.append(f"session {index + 1}: {s.kind}, coupons made {printed}, measured {measured}, "
                     f"{len(s.measurements)}/{len(s.coupon_set.coupons)} coupons")
        for coupon in s.coupon_set.ordered():
            if coupon.id in s.measurements:
                lines.append(f"  {coupon.describe()}: {measurement_text(coupon, s.measurements[coupon.id])}")
    return lines


def fit_text(fit: CurveFit, unit: str, scale: float = 1.0) -> list[str]:
    lines = [f"  fit: {fit.quality(scale, unit)}"]
    for p in fit.points:
        spread = f" +- {p.std * scale:.4g} (n={p.n})" if p.n else ""
        lines.append(f"    {x_label(fit.x_name, p.x):>20s}: mean {p.mean * scale:.4g}{spread}, "
                     f"fitted {p.fitted * scale:.4g} +- {p.sigma * scale:.2g}{' ' + unit if unit else ''}")
    lines += [f"  WARNING: {w}" for w in fit.warnings]
    return lines


def calibration_report(profile, *, path=None, material=None) -> str:
    """What `calibrate show` prints: sessions, fits with their quality, the parameters in use."""
    cal_path, cal = _read_if_any(profile, material, path)
    lines = [f"calibration file: {cal_path}" + ("" if cal else " (none yet)")]
    if cal:
        lines += sessions_text(cal)
    shrink = shrinkage_fit(cal, path=cal_path)
    lines.append("shrinkage ratio alpha vs layer thickness" + ("" if shrink else " (documented defaults)"))
    lines += fit_text(shrink or default_shrinkage_fit(), "")
    bend = bending_fit(cal, path=cal_path)
    lines.append("bending theta vs actuator layers" + (f" at {bend[1]:g} mm layers" if bend else " (documented defaults)"))
    lines += fit_text(bend[0] if bend else default_bending_fit(), "deg/mm", math.degrees(1))
    choice = shrinkage_choice(profile, path=path, material=material)
    curve = bending_curve(profile, path=path, material=material)
    lines.append(f"shrinkage method uses: {choice.layer_height_mm:g} mm layers, alpha {choice.alpha:.3f}"
                 f" +- {choice.alpha_sigma:.3f} [{choice.source}]")
    pts = ", ".join(f"{k}: {math.degrees(t):.3f}" for k, t in curve.points)
    lines.append(f"bending method uses: {curve.layer_height_mm:g} mm layers, deg/mm by actuator layers {pts}; "
                 f"it picks the fewest layers that reach the mesh's largest bend [{curve.source}]")
    return "\n".join(lines)


def plot_calibration(png_path, profile, *, path=None, material=None) -> Path:
    """Both curves as the paper's Figures 5 and 13: points with their spread, the fit, its band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cal_path, cal = _read_if_any(profile, material, path)
    shrink = shrinkage_fit(cal, path=cal_path) or default_shrinkage_fit()
    bend = bending_fit(cal, path=cal_path)
    bend_fit = bend[0] if bend else default_bending_fit()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    _plot_fit(axes[0], shrink, 1.0, "actuator layer thickness (mm)", "shrinkage ratio (final / initial)",
              "shrinkage vs layer thickness (cf. paper Fig. 5)")
    _plot_fit(axes[1], bend_fit, math.degrees(1), "actuator layers", "bending (deg / mm)",
              "bending vs actuator layers (cf. paper Fig. 13)")
    fig.suptitle(f"{profile.name}, {cal.material if cal else material_key(profile, material)}")
    fig.tight_layout()
    png_path = Path(png_path)
    with atomic_writer(png_path, "wb") as fh:
        fig.savefig(fh, format="png")
    plt.close(fig)
    return png_path


def _plot_fit(ax, fit: CurveFit, scale: float, xlabel: str, ylabel: str, title: str) -> None:
    xs = np.array([p.x for p in fit.points])
    measured = any(p.n for p in fit.points)
    ax.errorbar(xs, [p.mean * scale for p in fit.points], yerr=[p.std * scale for p in fit.points],
                fmt="o", capsize=3, label="measured (mean, spread)" if measured else "documented default")
    if len(xs) > 1:
        grid = np.linspace(xs[0], xs[-1], 100)
        ys = np.array([fit.value(x) for x in grid]) * scale
        band = np.array([fit.sigma_at(x) for x in grid]) * scale
        ax.plot(grid, ys, "-", label="monotone fit")
        ax.fill_between(grid, ys - band, ys + band, alpha=0.25, label="fit uncertainty")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title + ("" if measured else "\nuncalibrated: documented defaults"), fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
