"""The simulation stage: a pattern in, its predicted morph, deviation and load test out."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import UserError
from .fit import Fit, best_fit
from .frame import FrameModel, FrameResult, solve_frame
from .inputs import from_pattern, read_pattern_json
from .loadcase import LOAD_AT, SUPPORTS, choose_loads, choose_supports
from .model import Material, PatternInput, RodModel, build_model, material_from_profile
from .morph import DEFAULT_RAMP, MorphResult, gravity_forces, solve_morph
from .start import state_on_target

FORMULATION = ("corotational Euler-Bernoulli rod elements with nodal frames (exact Hessian in "
               "exponential-map coordinates; Crisfield 1997 vol. 2 ch. 17, Battini & Pacoste 2002)")

DEFAULT_LOAD_N = 10.0
WATER_G_CM3 = 1.0


@dataclass
class LoadTest:
    frame: FrameModel
    result: FrameResult
    strength_mpa: float
    support: str
    at: str
    total_load_n: float
    edge_utilisation: np.ndarray  # (E,) highest stress / strength over each pattern edge's elements

    @property
    def safety_factor(self) -> float:
        s = self.result.max_stress_mpa
        return float("inf") if s <= 0 else self.strength_mpa / s


@dataclass
class SimulationResult:
    method: str
    vertices_2d: np.ndarray  # (n, 2) flat, pattern.json order
    edges: np.ndarray  # (E, 2)
    predicted_mm: np.ndarray  # (n, 3) predicted vertices, fitted onto the target when there is one
    target_mm: np.ndarray | None  # (n, 3) vertices_3d
    fit: Fit | None
    morph: MorphResult
    model_nodes_mm: np.ndarray  # (N, 3) every rod node, in the same frame as predicted_mm
    model_elements: np.ndarray  # (M, 2)
    load_test: LoadTest | None
    material: Material
    gravity: bool
    infeasible_edges: list[int] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    load_test_error: str | None = None  # why a load test that was only wanted (not required) did not run

    @property
    def deviation_mm(self) -> dict | None:
        if self.fit is None:
            return None
        return {"mean": self.fit.mean_mm, "max": self.fit.max_mm}

    def summary(self) -> dict:
        """The figures a design report shows."""
        out = {"converged": self.morph.converged, "branch": self.morph.branch, "time_s": round(self.morph.time_s, 3)}
        if self.fit is not None:
            out.update(deviation_mm={"mean": round(self.fit.mean_mm, 3), "max": round(self.fit.max_mm, 3)},
                       deviation_pct_of_diagonal={"mean": round(self.fit.mean_pct, 3),
                                                  "max": round(self.fit.max_pct, 3)},
                       mirrored=self.fit.mirrored)
        if self.load_test is not None:
            lt = self.load_test
            out["load_test"] = {"support": lt.support, "at": lt.at, "load_n": lt.total_load_n,
                                "max_displacement_mm": round(lt.result.max_displacement_mm, 4),
                                "max_stress_mpa": round(lt.result.max_stress_mpa, 4),
                                "safety_factor": round(lt.safety_factor, 3)}
        return out


def simulate_input(pat: PatternInput, material: Material, *, gravity: bool = False,
                   bath_density_g_cm3: float = WATER_G_CM3, load_test: bool = True,
                   support: str = "corners", load_n: float = DEFAULT_LOAD_N, at: str = "center",
                   steps=DEFAULT_RAMP, from_target: bool = False,
                   load_test_required: bool = True) -> SimulationResult:
    """Morph prediction, deviation and (optionally) load test of one pattern.

    ``load_test_required=False`` (the design's default test): a load test that cannot apply to
    this pattern (every node a support, say) is left out, its reason in ``load_test_error``,
    and the prediction is kept.
    """
    if support not in SUPPORTS:
        raise UserError(f"unknown support {support!r}; use one of: {', '.join(SUPPORTS)}")
    if at not in LOAD_AT:
        raise UserError(f"unknown load position {at!r}; use one of: {', '.join(LOAD_AT)}")
    if load_test and not (np.isfinite(load_n) and load_n >= 0):  # refused before the morph's work
        raise UserError(f"--load must be a force in N, zero or more (got {load_n})")
    if len(pat.edges) == 0:
        raise UserError("the pattern has no beams to simulate")
    timings = {}
    t0 = time.perf_counter()
    model = build_model(pat, material)
    timings["model"] = time.perf_counter() - t0
    force = gravity_forces(model, bath_density_g_cm3) if gravity else None
    start = state_on_target(model, pat.vertices_3d) if from_target and pat.vertices_3d is not None else None
    morph = solve_morph(model, steps=steps, node_force_n=force, start_from=start)
    timings["morph"] = morph.time_s
    n = model.n_vertices
    notes = list(morph.notes)
    fit = None
    nodes, directors = morph.x, _up_vectors(model, morph)
    if pat.vertices_3d is not None:
        fit = best_fit(morph.x[:n], pat.vertices_3d, allow_mirror=True)
        nodes, directors = fit.apply(morph.x), fit.apply_vectors(directors)
    infeasible = [] if pat.feasible is None else np.flatnonzero(~pat.feasible).tolist()
    if infeasible:
        notes.append(f"{len(infeasible)} infeasible edges enter with what their printed actuators reach")
    result = SimulationResult(method=pat.method, vertices_2d=pat.vertices, edges=pat.edges,
                              predicted_mm=nodes[:n], target_mm=pat.vertices_3d, fit=fit, morph=morph,
                              model_nodes_mm=nodes, model_elements=model.el.conn, load_test=None,
                              material=material, gravity=gravity, infeasible_edges=infeasible,
                              timings=timings, notes=notes)
    if load_test:
        t1 = time.perf_counter()
        try:
            result.load_test = run_load_test(model, pat, nodes, directors, material, support=support,
                                             load_n=load_n, at=at)
        except UserError as exc:
            if load_test_required:
                raise
            result.load_test_error = str(exc)
        timings["load_test"] = time.perf_counter() - t1
    return result


def _up_vectors(model: RodModel, morph: MorphResult) -> np.ndarray:
    """The section's height direction of each element in the predicted shape (mean of its ends)."""
    conn = model.el.conn
    nA = np.einsum("mab,mb->ma", morph.R[conn[:, 0]], model.el.n_loc[:, 0])
    nB = np.einsum("mab,mb->ma", morph.R[conn[:, 1]], model.el.n_loc[:, 1])
    up = nA + nB
    return up / np.maximum(np.linalg.norm(up, axis=1), 1e-12)[:, None]


def run_load_test(model: RodModel, pat: PatternInput, nodes: np.ndarray, up: np.ndarray, material: Material,
                  *, support: str, load_n: float, at: str) -> LoadTest:
    """Linear frame of the predicted shape: every rod element a beam; porous ones narrower.

    A porous element (joint or porous beam) of infill ``rho`` is given the width ``rho w`` --
    the same area, so the same axial stiffness, as the rule of mixtures of the morph model --
    since simulation.json describes elements by their section alone.
    """
    n = model.n_vertices
    supports = choose_supports(support, pat.vertices, pat.edges, nodes[:n])
    load_nodes, forces = choose_loads(at, load_n, nodes[:n], supports)
    fm = FrameModel(nodes=nodes, elements=model.el.conn, width_mm=model.width_mm * model.density,
                    height_mm=model.height_mm, up=up, e_mpa=material.e_mpa, nu=material.nu,
                    supports=supports, load_nodes=load_nodes, load_forces_n=forces)
    res = solve_frame(fm)
    util = np.zeros(len(pat.edges))
    has = model.edge >= 0
    np.maximum.at(util, model.edge[has], res.stress_mpa[has] / material.strength_mpa)
    return LoadTest(frame=fm, result=res, strength_mpa=material.strength_mpa, support=support, at=at,
                    total_load_n=float(load_n), edge_utilisation=util)


def simulate_pattern(pattern, profile=None, *, gravity: bool = False, load_test: bool = True,
                     support: str = "corners", load_n: float = DEFAULT_LOAD_N, at: str = "center",
                     steps=DEFAULT_RAMP, from_target: bool = False,
                     load_test_required: bool = True) -> SimulationResult:
    """Simulate the in-memory Pattern of ``fourdmesh.design.run_design`` (``result.pattern``)."""
    return simulate_input(from_pattern(pattern), _material(profile), gravity=gravity,
                          bath_density_g_cm3=_bath(profile), load_test=load_test, support=support,
                          load_n=load_n, at=at, steps=steps, from_target=from_target,
                          load_test_required=load_test_required)


def simulate_design_folder(outdir, profile=None, *, gravity: bool = False, load_test: bool = True,
                           support: str = "corners", load_n: float = DEFAULT_LOAD_N, at: str = "center",
                           write: bool = True, steps=DEFAULT_RAMP) -> tuple[SimulationResult, dict[str, Path]]:
    """Simulate OUTDIR/pattern.json; with ``write``, add simulation.json, predicted.obj/.png to OUTDIR.

    ``profile`` defaults to the one report.json names (else stacker_s4).
    """
    from .output import write_outputs

    outdir = Path(outdir)
    if not outdir.is_dir():
        raise UserError(f"{outdir}: no such folder; give the folder `fourdmesh design -o` wrote")
    path = outdir / "pattern.json"
    if not path.exists():
        pieces = sorted(p.parent.name for p in outdir.glob("*/pattern.json"))
        if pieces:
            raise UserError(f"{outdir}: a multi-piece design; simulate one piece at a time, e.g. "
                            f"`fourdmesh simulate {outdir / pieces[0]}` ({len(pieces)} pieces)")
        raise UserError(f"{outdir}: no pattern.json; give the folder `fourdmesh design -o` wrote")
    pat, _ = read_pattern_json(path)
    if profile is None:
        profile = _profile_of(outdir)
    res = simulate_input(pat, _material(profile), gravity=gravity, bath_density_g_cm3=_bath(profile),
                         load_test=load_test, support=support, load_n=load_n, at=at, steps=steps)
    written = write_outputs(res, outdir) if write else {}
    return res, written


def _profile_of(outdir: Path):
    import json

    from ..profile import load_profile

    name = "stacker_s4"
    try:
        name = json.loads((outdir / "report.json").read_text(encoding="utf-8")).get("profile") or name
    except (OSError, ValueError, AttributeError):
        pass
    try:
        return load_profile(name)
    except UserError:
        return load_profile("stacker_s4")


def _material(profile) -> Material:
    return Material() if profile is None else material_from_profile(profile)


def _bath(profile) -> float:
    trig = getattr(profile, "trigger", None)
    sugar = getattr(trig, "sugar_density_g_cm3", None) if trig is not None else None
    return float(sugar) if sugar else WATER_G_CM3
