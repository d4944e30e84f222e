"""The beam length (net spacing) of a design in pieces: which lengths are tried, which one wins.

Shrinkage, as the one-piece density search (pattern.density) goes: lengths from fine to coarse,
never one whose beam mesh strays beyond the fidelity bound; when even the first (the surface's
default length) strays beyond it, shorter ones (coarse to fine, at least two beam widths) are
tried. Each length is cut into the fewest pieces that fit and are feasible; the winner is the
length with the **fewest pieces**, and among those (``PREFER``) the **finest**, as the one-piece
search prefers: it follows the surface best. (``"coarsest"`` takes the most actuator room and
the shortest print instead; on the 420 x 400 mm chair seat it picks 121 mm beams, 5.5 mm from
the surface, where the finest with as few pieces, 48.5 mm, is 1.1 mm.) Past the first feasible
length a coarser one is only cut into fewer pieces than the best so far (``max_pieces``), so the
search gets cheaper as it goes. Only the winner is built (toolpaths, G-code, prediction).

With a count given (``--pieces``), and for bending, whose pieces are cut for size only (a net's
curvature limit is the same in any piece), the first feasible length wins, as for one piece.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

from .split import NoCut

# Among the lengths with the fewest pieces: "finest" (as pattern.density) or "coarsest".
PREFER = "finest"


@dataclass
class Plan:
    """One length tried: its cut, how many of its edges are infeasible, and how to build it."""

    length_mm: float
    n_pieces: int
    infeasible: int
    deviation_mm: float
    build: Callable[[], object]  # -> PiecesResult


@dataclass
class Search:
    plan: Plan | None
    tried: list[str]
    error: Exception | None


def search_lengths(lengths, finer, plan_at: Callable, bound_mm: float, *, mode: str = PREFER,
                   max_pieces: int | None) -> Search:
    """``plan_at(length, max_pieces) -> Plan | None`` (None: beyond the fidelity bound; NoCut:
    no cut into at most ``max_pieces`` pieces that fit). ``mode``: "finest" or "coarsest" among the
    lengths with the fewest pieces, or "first" (the first feasible length)."""
    if mode not in ("finest", "coarsest", "first"):
        raise ValueError(f"mode {mode!r}")
    plans, tried, error = [], [], None
    cap = max_pieces

    def attempt(length) -> str:
        nonlocal cap, error
        try:
            plan = plan_at(length, cap)
        except NoCut as exc:  # at this length no cut does as well: a coarser one has longer beams
            error = exc
            tried.append(f"{length:.1f} mm -> no cut" + ("" if not cap else " into one piece" if cap == 1 else
                                                      f" into at most {cap} pieces"))
            return "nocut"
        if plan is None:
            tried.append(f"{length:.1f} mm -> beyond the fidelity bound {bound_mm:.2f} mm")
            return "beyond"
        plans.append(plan)
        tried.append(f"{length:.1f} mm -> {plan.n_pieces} pieces, {plan.infeasible} infeasible, "
                     f"deviation {plan.deviation_mm:.2f} mm")
        if plan.infeasible == 0:
            if mode == "first":
                return "done"
            fewer = plan.n_pieces - (mode == "finest")  # as many pieces again only to be coarser
            cap = fewer if cap is None else min(cap, fewer)
            if cap < 1:
                return "done"
        return "ok"

    first = None
    for length in lengths:
        state = attempt(length)
        first = state if first is None else first
        if state in ("beyond", "done"):  # coarser lengths only stray further
            break
    if first == "beyond":  # even the default length strays: shorter beams follow the surface better
        for length in finer:
            if attempt(length) in ("ok", "done") and plans[-1].infeasible == 0:
                break
    feasible = [p for p in plans if p.infeasible == 0]
    if feasible:
        key = (lambda p: (p.n_pieces, -p.length_mm)) if mode == "coarsest" else (lambda p: (p.n_pieces, p.length_mm))
        return Search(min(feasible, key=key), tried, error)
    best = min(plans, key=lambda p: (p.infeasible, p.n_pieces, -p.length_mm), default=None)
    return Search(best, tried, error)
