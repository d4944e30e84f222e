"""Calibration: coupons, measured results, monotone curve fits, and what the designs use.

The 4DMesh paper calibrates two curves per printer and material and warns that they differ
from machine to machine (``seed`` paper, Figures 5 and 13):

* shrinkage ratio alpha (final / initial length of an actuator block) versus the actuator's
  layer thickness -- the shrinkage method prints at the thickness with the smallest alpha;
* bending performance theta (radians of bend per mm of bi-component length) versus the number
  of actuator layers under the constraint layers -- the bending method picks the layer count
  that reaches the mesh's largest bend and varies the bi-component length.

The work is in four modules this one re-exports (callers import ``fourdmesh.calibration``):
:mod:`~fourdmesh.calibration.data` (the file's model, the checks of a measurement, load and
save), :mod:`~fourdmesh.calibration.record` (typed values, each stored at once),
:mod:`~fourdmesh.calibration.coupons` (coupon patterns, bed map, G-code) and
:mod:`~fourdmesh.calibration.fit` (monotone fits). Here: the fits of a calibration file, what
the designs use, the report and the plot. The flow::

    shrinkage_coupons / bending_coupons -> (Patterns, CouponSet) -> coupon_toolpaths -> G-code
    CouponSet + each typed value -> parse_measurement -> Recorder.store -> calibration YAML (at once)
    calibration YAML -> load_calibration -> shrinkage_fit / bending_fit -> CurveFit
    CurveFit -> shrinkage_choice / bending_curve -> the design pipeline

One YAML file per printer and material lives in ``fsutil.data_dir() / "calibration"``; every
session (the coupon set that was printed, when, and what was measured) is kept, re-calibrating
appends a session, and the fits use the newest complete session of each kind (an open one,
measured half-way, only while there is no complete one).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .. import defaults
from .coupons import (
    GAP_X_MM, GAP_Y_MM, dot_size_mm, coupon_patterns, shrinkage_coupons, bending_coupons, coupon_map_text,
    coupon_toolpaths, write_coupons, coupon_bed_rect,
)
from .data import (
    ENV_CALIBRATION, Kind, KINDS, ALPHA_MIN_PLAUSIBLE, ARC_GROWTH_TOLERANCE, LENGTH_RESOLUTION_MM,
    ANGLE_RESOLUTION_DEG, DEFAULT_SOURCE, CouponSpec, CouponSet, Coupon, Measurement, Session, CalibrationFile,
    profile_stem, material_key, calibration_path, load_calibration, calibration_to_yaml, save_calibration,
    open_for_update, calibration_in_force, alpha_of, arc_angle_deg, arc_length_mm, bend_angle_deg, theta_of,
    check_measurement, Status,
)
from .record import (
    parse_measurement, validate_measurement, prompt_for, parse_assignments, id_list, session_state, RecordTarget,
    measurement_text, record_target, Recorded, store_values, record_measurements, add_coupon_session, Recorder,
)
from .fit import CurvePoint, CurveFit, x_label, pava, fit_curve
from ..errors import UserError
from ..fsutil import atomic_writer


def _session_in_use(cal: CalibrationFile | None, kind: str) -> tuple[int, Session, tuple[str, ...]] | None:
    """The session the fits of ``kind`` use, and why it needs a word: (index, session, warnings).

    The newest complete session; a newer open one (measured half-way) waits until it is
    complete, so a few values typed before an interruption never replace a whole curve. With
    no complete session, the newest open one that holds measurements, said to be open.
    """
    if cal is None:
        return None
    measured = [(i, s) for i, s in enumerate(cal.sessions) if s.kind == kind and s.measurements]
    if not measured:
        return None
    complete = [(i, s) for i, s in measured if s.status == "complete"]
    index, session = complete[-1] if complete else measured[-1]
    warnings = []
    if session.status == "open":
        warnings.append(f"{session_state(session, index + 1)}: the fit uses what it holds so far; finish it "
                        f"with `fourdmesh calibrate record {kind}`")
    newer = [(i, s) for i, s in measured if i > index]
    if newer:
        i, s = newer[-1]
        warnings.append(f"{session_state(s, i + 1)}: not used until it is complete (the fit uses session "
                        f"{index + 1}); finish it with `fourdmesh calibrate record {kind}`")
    return index, session, tuple(warnings)


def _session_label(path, index: int, session: Session) -> str:
    when = session.measured.date().isoformat() if session.measured else "undated"
    n, total = len(session.measurements), len(session.coupon_set.coupons)
    held = f"{n} coupons" if session.status == "complete" else f"OPEN, {n} of {total} coupons"
    return f"calibration {path} (session {index + 1}, measured {when}, {held})"


def session_fit(session: Session, *, source: str) -> CurveFit:
    """The monotone fit of one session's measurements (alpha, or theta per mm, against its x)."""
    samples: dict[float, list[float]] = {}
    for cid, m in session.measurements.items():
        coupon = session.coupon_set.coupon(cid)
        value = alpha_of(coupon, m.final_length_mm) if session.kind == "shrinkage" else theta_of(coupon, m)
        samples.setdefault(coupon.x, []).append(value)
    if session.kind == "shrinkage":
        return fit_curve(samples, quantity="alpha", x_name="layer_height_mm", expect_increasing=True,
                         resolution=LENGTH_RESOLUTION_MM / session.coupon_set.actuator_length_mm, source=source)
    return fit_curve(samples, quantity="theta_rad_per_mm", x_name="actuator_layers", expect_increasing=True,
                     resolution=math.radians(ANGLE_RESOLUTION_DEG) / session.coupon_set.actuator_length_mm,
                     source=source)


def _fit_in_use(cal: CalibrationFile | None, kind: str, path) -> tuple[CurveFit, Session] | None:
    found = _session_in_use(cal, kind)
    if found is None:
        return None
    index, session, warnings = found
    fit = session_fit(session, source=_session_label(path, index, session))
    return dataclasses.replace(fit, warnings=fit.warnings + warnings), session


def shrinkage_fit(cal: CalibrationFile | None, *, path="") -> CurveFit | None:
    """alpha versus layer thickness from the shrinkage session in use (:func:`_session_in_use`), or None."""
    found = _fit_in_use(cal, "shrinkage", path)
    return found[0] if found else None


def bending_fit(cal: CalibrationFile | None, *, path="") -> tuple[CurveFit, float] | None:
    """(theta versus actuator layers, the coupons' layer height) from the bending session in use."""
    found = _fit_in_use(cal, "bending", path)
    if found is None:
        return None
    fit, session = found
    return fit, next(iter(session.coupon_set.coupons.values())).layer_height_mm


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


def shrinkage_choice(profile, *, path=None, material=None, allow_extrapolation: bool = False,
                     layer_height_mm: float | None = None) -> ShrinkageChoice:
    """The layer thickness with the smallest shrinkage ratio and its alpha (the paper's choice).

    ``layer_height_mm`` asks for alpha at that thickness instead; outside the measured range
    it is refused unless ``allow_extrapolation``. Without a calibration: the documented
    defaults, ``calibrated=False``.
    """
    cal_path, cal = calibration_in_force(profile, material, path)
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
    cal_path, cal = calibration_in_force(profile, material, path)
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


# -- the report ----------------------------------------------------------------------------


def sessions_text(cal: CalibrationFile) -> list[str]:
    lines = []
    for index, s in enumerate(cal.sessions):
        printed = s.printed.isoformat() if s.printed else "-"
        measured = s.measured.isoformat() if s.measured else "not yet measured"
        lines.append(f"session {index + 1}: {s.kind}, {s.status}, coupons made {printed}, measured {measured}, "
                     f"{len(s.measurements)}/{len(s.coupon_set.coupons)} coupons")
        for coupon in s.coupon_set.ordered():
            if coupon.id in s.measurements:
                lines.append(f"  {coupon.describe()}: {measurement_text(coupon, s.measurements[coupon.id])}")
            elif coupon.id in s.skipped:
                lines.append(f"  {coupon.describe()}: skipped (lost or broken)")
        if s.status == "open" and (s.measurements or s.skipped):
            lines.append(f"  still missing {id_list(c.id for c in s.missing())}: run `fourdmesh calibrate "
                         f"record {s.kind}` to continue")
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
    cal_path, cal = calibration_in_force(profile, material, path)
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

    cal_path, cal = calibration_in_force(profile, material, path)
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
