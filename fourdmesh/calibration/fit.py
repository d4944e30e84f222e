"""Monotone fits of a measured curve with their uncertainty.

Plain numbers in, a :class:`CurveFit` out: nothing here knows about coupons or files.
:mod:`fourdmesh.calibration` is the entry point and re-exports this.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import UserError


# -- fits ------------------------------------------------------------------------------
#
# Both curves are monotone in the paper (thinner layers shrink more; more actuator layers
# bend more) and are measured at a handful of points with a few copies each. Fitting them:
#   1. average the copies at each point (mean, sample spread, count);
#   2. isotonic regression (pool adjacent violators, weighted by copy count) in the
#      direction that fits better -- a least-squares monotone fit with no shape assumed
#      beyond monotonicity, which five points cannot support;
#   3. a monotone cubic (PCHIP) through the isotonic values: smooth, never overshoots,
#      stays monotone, and passes through the averages when they are already monotone.
# Uncertainty at a point = sqrt(sem^2 + rms^2): the copies' standard error plus the residual
# spread the monotone fit leaves; linear in between. A point whose average departs from the
# fit by more than twice its own spread (or the instrument's resolution) is inconsistent.


@dataclass(frozen=True)
class CurvePoint:
    x: float
    mean: float
    std: float  # sample spread of the copies (0 for one copy)
    n: int  # copies measured (0 for a documented default)
    fitted: float
    sigma: float  # uncertainty of the fitted value


@dataclass(frozen=True)
class CurveFit:
    quantity: str  # "alpha" | "theta_rad_per_mm"
    x_name: str  # "layer_height_mm" | "actuator_layers"
    points: tuple[CurvePoint, ...]
    increasing: bool
    residual_rms: float
    warnings: tuple[str, ...] = ()
    source: str = ""

    @property
    def x_range(self) -> tuple[float, float]:
        return self.points[0].x, self.points[-1].x

    def value(self, x: float, *, allow_extrapolation: bool = False) -> float:
        """The fitted value at ``x``; outside the measured range only when allowed."""
        lo, hi = self.x_range
        xs = np.array([p.x for p in self.points])
        ys = np.array([p.fitted for p in self.points])
        if lo - 1e-9 <= x <= hi + 1e-9:
            if len(xs) == 1:
                return float(ys[0])
            from scipy.interpolate import PchipInterpolator

            return float(PchipInterpolator(xs, ys)(min(max(x, lo), hi)))
        if not allow_extrapolation:
            raise UserError(f"{x_label(self.x_name, x)} is outside the measured range {lo:g}-{hi:g} of "
                            f"{self.source or 'the calibration'}; calibrate there, or force extrapolation")
        if len(xs) == 1:
            return float(ys[0])
        # Beyond the data a straight line along the end secant: a cubic's end behaviour is noise.
        i = (0, 1) if x < lo else (-2, -1)
        slope = (ys[i[1]] - ys[i[0]]) / (xs[i[1]] - xs[i[0]])
        end = 0 if x < lo else -1
        return float(ys[end] + slope * (x - xs[end]))

    def sigma_at(self, x: float) -> float:
        xs = [p.x for p in self.points]
        return float(np.interp(x, xs, [p.sigma for p in self.points]))

    def quality(self, scale: float = 1.0, unit: str = "") -> str:
        """One line: how much data, which way, and how well a monotone curve explains it."""
        n = sum(p.n for p in self.points)
        if n == 0:
            return "documented defaults, not measured"
        pooled = _pooled_std(self.points) * scale
        unit = f" {unit}" if unit else ""
        return (f"{len(self.points)} points from {n} coupons, {'rising' if self.increasing else 'falling'}; "
                f"residual rms {self.residual_rms * scale:.3g}{unit}, copy spread {pooled:.3g}{unit}")


def x_label(x_name: str, x: float) -> str:
    return f"{x:g} mm layers" if x_name == "layer_height_mm" else f"{x:g} actuator layers"


def pava(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted least-squares non-decreasing fit (pool adjacent violators)."""
    blocks: list[list[float]] = []  # [value, weight, count]
    for yi, wi in zip(y, w):
        blocks.append([float(yi), float(wi), 1])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            v2, w2, c2 = blocks.pop()
            v1, w1, c1 = blocks.pop()
            blocks.append([(v1 * w1 + v2 * w2) / (w1 + w2), w1 + w2, c1 + c2])
    return np.concatenate([np.full(c, v) for v, _, c in blocks])


def _pooled_std(points) -> float:
    dof = sum(max(p.n - 1, 0) for p in points)
    if dof == 0:
        return 0.0
    return math.sqrt(sum(max(p.n - 1, 0) * p.std**2 for p in points) / dof)


def fit_curve(samples: dict[float, list[float]], *, quantity: str, x_name: str, expect_increasing: bool,
              resolution: float, source: str = "") -> CurveFit:
    """Monotone fit of ``{x: [values of the copies]}`` (see the comment above)."""
    xs = sorted(x for x, v in samples.items() if v)
    if not xs:
        raise ValueError("no samples to fit")
    means = np.array([np.mean(samples[x]) for x in xs])
    stds = np.array([np.std(samples[x], ddof=1) if len(samples[x]) > 1 else 0.0 for x in xs])
    counts = np.array([len(samples[x]) for x in xs], dtype=float)
    up = pava(means, counts)
    down = -pava(-means, counts)
    sse_up, sse_down = float(np.sum(counts * (means - up) ** 2)), float(np.sum(counts * (means - down) ** 2))
    increasing = sse_up < sse_down - 1e-15 or (abs(sse_up - sse_down) <= 1e-15 and expect_increasing)
    fitted = up if increasing else down
    rms = math.sqrt(float(np.sum(counts * (means - fitted) ** 2) / np.sum(counts)))
    raw = [CurvePoint(float(x), float(m), float(s), int(n), float(f), 0.0)
           for x, m, s, n, f in zip(xs, means, stds, counts, fitted)]
    pooled = _pooled_std(raw)
    points = tuple(
        CurvePoint(p.x, p.mean, p.std, p.n, p.fitted,
                   math.sqrt(((p.std if p.n > 1 else pooled) ** 2) / p.n + rms**2)) for p in raw)
    warnings = _fit_warnings(points, increasing, expect_increasing, resolution, pooled, quantity, x_name)
    return CurveFit(quantity, x_name, points, increasing, rms, tuple(warnings), source)


def _fit_warnings(points, increasing, expect_increasing, resolution, pooled, quantity, x_name) -> list[str]:
    out = []
    label = x_name.replace("_mm", "").replace("_", " ")
    if len(points) < 3:
        out.append(f"only {len(points)} {label} value{'s' if len(points) > 1 else ''} measured: the {quantity} "
                   f"curve needs at least 3 to show its trend")
    bad = []
    for p in points:
        spread = max((p.std if p.n > 1 else pooled) / math.sqrt(p.n), resolution)
        if abs(p.mean - p.fitted) > 2 * spread:
            bad.append(f"{p.x:g}")
    if bad:
        out.append(f"{quantity} is not monotone beyond the copies' spread at {label} {', '.join(bad)}: "
                   f"check those coupons' numbers and measurements, or print them again")
    if len(points) > 1 and increasing != expect_increasing and len({p.fitted for p in points}) > 1:
        trend = "rises" if increasing else "falls"
        out.append(f"{quantity} {trend} with {label}, against the paper's trend; check the coupon numbering")
    return out
