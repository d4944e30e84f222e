"""The density search: the finest beam length (or net spacing) that is feasible and faithful.

Shorter beams follow the surface better (a triangle's sagitta grows as L^2 / R; a net's holes
as its spacing) but leave relatively less of each beam to its actuator (the joints take about
a fixed length at each end). The search tries lengths from fine to coarse and takes the first
whose every edge is feasible, never one whose deviation from the surface is beyond
``--max-deviation``. When none is both, it says which limit decided and what would be needed:

* the fidelity bound -- a longer beam would be feasible, at a deviation of D mm: the one line
  names that deviation (``needed_deviation_mm``);
* the material -- no length within reach is feasible: the one line names the shrinkage ratio
  alpha (or the bending theta) that would make the best try feasible, or the curvature limit.

:class:`DensityVerdict` is plain data, so that a caller designing in pieces can run the search
per piece and split where a verdict is not ok.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from ..errors import UserError

# Beam lengths (net spacings) tried, as factors of the surface's default length, fine to coarse.
SEARCH_FACTORS = (1.0, 1.1, 1.2, 1.3, 1.45, 1.6, 1.75, 1.9, 2.1, 2.3, 2.5)
# Shorter beams, coarse to fine, tried only when the default length is feasible but strays beyond
# the fidelity bound (never below two beam widths: the holes of the net at least a beam wide).
FINER_FACTORS = (0.85, 0.7, 0.6, 0.5, 0.4)


@dataclass(frozen=True)
class DensityTry:
    length_mm: float
    edges: int
    infeasible: int
    deviation_mm: float
    deviation_pct: float
    worst_ratio: float  # required / available over edges (shrink or bend); <= 1 feasible
    needed: float | None  # shrinkage: the alpha that would make every edge fit; bending: the theta


@dataclass(frozen=True)
class DensityVerdict:
    method: str
    ok: bool
    decided_by: str  # "actuator room" | "shortest beam" | "fidelity bound" | "material" | "curvature limit" | "given"
    chosen_mm: float | None
    max_deviation_mm: float
    diagonal_mm: float
    message: str
    tries: list[DensityTry] = field(default_factory=list)
    needed_deviation_mm: float | None = None
    needed_alpha: float | None = None  # shrinkage
    needed_theta_rad_per_mm: float | None = None  # bending
    searched: bool = True  # False: the user gave the length (the design is reported, not refused)

    def as_dict(self) -> dict:
        return asdict(self)


class DesignRefused(UserError):
    """No density is both feasible and within the fidelity bound (exit 2); ``verdict`` says why."""

    def __init__(self, verdict: DensityVerdict):
        super().__init__(verdict.message)
        self.verdict = verdict


def _worst_and_needed(pattern) -> tuple[float, float | None]:
    from .actuate import room_mm

    req = np.asarray(pattern.required_mm, dtype=float)
    avail = np.asarray(pattern.available_mm, dtype=float)
    # Edges that print no actuator yet are feasible (stubs, bends left to the joints) do not count.
    active = (req > 1e-12) & ~(np.asarray(pattern.feasible) & (avail <= 0))
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(active, req / np.where(avail > 0, avail, np.nan), 0.0)
    ratio = np.where(np.isnan(ratio), np.inf, ratio)
    worst = float(ratio.max(initial=0.0))
    room = room_mm(pattern)
    with np.errstate(divide="ignore", invalid="ignore"):
        per_mm = np.where(active & (room > 0), req / room, np.where(active, np.inf, 0.0))
    need = float(per_mm.max(initial=0.0))
    if pattern.flat.method == "shrinkage":
        return worst, (1.0 - need) if np.isfinite(need) and need < 1 else None
    return worst, need if np.isfinite(need) else None


def _mean_edge_mm(flat) -> float | None:
    v, e = getattr(flat, "vertices_3d", None), flat.edges
    if v is None or not len(e):
        return None
    return float(np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1).mean())


def search_density(lengths, try_one: Callable, measure: Callable, bound_mm: float, *, method: str,
                   diagonal_mm: float, given: bool = False, finer=()):
    """Try ``lengths`` fine to coarse: ``try_one(L) -> (pattern, *rest)``, ``measure(out) -> Fidelity``.

    When a length is feasible but strays beyond the bound, ``finer`` lengths (coarse to fine, all
    shorter than ``lengths[0]``) are tried next: shorter beams follow the surface better, and a
    refusal saying no length is both feasible and faithful must have tried them.

    Returns ``(out, fidelity, verdict)``: the chosen try, or when the verdict is not ok the try
    within the bound with the fewest infeasible edges (the first try if none is within it).
    """
    tries, chosen, fallback, needed_dev, needed_len = [], None, None, None, None

    def attempt(length):
        out = try_one(length)
        pattern = out[0]
        fid = measure(out)
        # A try that keeps no beam is no design, however "feasible" its empty edge list is.
        bad = int((~pattern.feasible).sum()) if len(pattern.flat.edges) else 1
        worst, need = _worst_and_needed(pattern)
        if given or not length:
            # A length the user gave (or --faces, which gives none) is reported as the beams came out:
            # --edge-length 1e9 does not print beams a kilometre long.
            length = _mean_edge_mm(pattern.flat) or length
        tries.append(DensityTry(float(length), int(len(pattern.flat.edges)), bad, fid.max_mm, fid.max_pct, worst, need))
        return out, fid, bad

    for length in lengths:
        out, fid, bad = attempt(length)
        within = fid.max_mm <= bound_mm or given
        if within and bad == 0:
            chosen = (out, fid)
            break
        if within and (fallback is None or bad < fallback[2]):
            fallback = (out, fid, bad)
        if not within and bad == 0:
            needed_dev, needed_len = fid.max_mm, tries[-1].length_mm  # feasible, but only this far from the surface
            fallback = fallback or (out, fid, bad)
            break
        fallback = fallback or (out, fid, bad)
    if chosen is None and needed_dev is not None and not given:
        for length in finer:
            out, fid, bad = attempt(length)
            if fid.max_mm <= bound_mm and bad == 0:
                chosen = (out, fid)
                break
    unit = "beam length" if method == "shrinkage" else "net spacing"
    pct = lambda mm: 100.0 * mm / diagonal_mm if diagonal_mm > 0 else float("nan")  # noqa: E731
    if chosen is not None:
        (out, fid), t = chosen, tries[-1]
        # Bending starts at the finest spacing the actuator room allows; shrinkage at the default length.
        decided = "given" if given else ("fidelity bound" if needed_dev is not None else
                                         "actuator room" if len(tries) > 1 or method == "bending" else "shortest beam")
        msg = (f"{unit} {t.length_mm:.1f} mm: every edge feasible (worst ratio {t.worst_ratio:.3f}), "
               f"deviation {fid.max_mm:.2f} mm = {fid.max_pct:.2f} % of the diagonal "
               f"(bound {bound_mm:.2f} mm); decided by {decided}")
        return out, fid, DensityVerdict(method, True, decided, t.length_mm, bound_mm, diagonal_mm, msg, tries,
                                        searched=not given)
    out, fid, _ = fallback
    best = min((t for t in tries if t.deviation_mm <= bound_mm or given), key=lambda t: (t.edges == 0, t.infeasible), default=tries[0])
    kw = {}
    if needed_dev is not None:
        decided = "fidelity bound"
        msg = (f"no {unit} is both feasible and within --max-deviation {bound_mm:.2f} mm "
               f"({pct(bound_mm):.1f} % of the diagonal): the finest feasible one, {needed_len:.1f} mm, "
               f"strays {needed_dev:.2f} mm ({pct(needed_dev):.1f} %) from the surface -- allow "
               f"--max-deviation {pct(needed_dev) + 0.05:.1f}% or split the surface into pieces")
    else:
        decided, msg = _material_limit(out[0], best, unit, bound_mm, pct, kw)
    return out, fid, DensityVerdict(method, False, decided, None, bound_mm, diagonal_mm, msg, tries,
                                    needed_deviation_mm=needed_dev, searched=not given, **kw)


def _material_limit(pattern, best: DensityTry, unit: str, bound_mm: float, pct, kw: dict) -> tuple[str, str]:
    lead = (f"no {unit} within --max-deviation {bound_mm:.2f} mm ({pct(bound_mm):.1f} %) is feasible: at best "
            f"({best.length_mm:.1f} mm) " + (f"{best.infeasible} of {best.edges} edges cannot reach their target"
                                             if best.edges else "the net keeps no beam on the surface"))
    if pattern.flat.method == "shrinkage":
        alpha = pattern.params["alpha"]
        if best.needed is not None:
            kw["needed_alpha"] = best.needed
            return "material", (f"{lead}; they would need a shrinkage ratio alpha <= {best.needed:.3f} (the "
                                f"calibration gives {alpha:.3f}) -- split the surface or use --method bending")
        return "material", f"{lead}; no alpha would do (no room for an actuator) -- split the surface"
    too = pattern.params.get("too_curved_edges") or []
    net = pattern.flat.info  # the net's BendingStats (flatten.chebyshev); a hand-made flat has none
    if too or getattr(net, "exceeds_curvature_limit", False):
        k, limit = net.max_curvature_per_mm, net.curvature_limit_per_mm
        return "curvature limit", (f"{lead}: the surface curves up to {k:.4f}/mm, beyond the material's "
                                   f"{limit:g}/mm (profile material.max_bending_curvature_per_mm) -- "
                                   "no net can bend that far; flatten the design or use a stronger material")
    if best.needed is not None:
        kw["needed_theta_rad_per_mm"] = best.needed
    theta = pattern.params["theta_rad_per_mm"]
    need = "" if best.needed is None else f"; they would need theta >= {best.needed:.4f} rad/mm (has {theta:.4f})"
    return "material", f"{lead}{need} -- split the surface or allow a larger --max-deviation"
