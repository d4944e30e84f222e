"""The design report: what was made, how long it prints, what cannot work, and how to trigger it.

:func:`build_report` turns a finished design into a plain dict (``report.json`` and
``--json``); :func:`format_report` renders it as ``report.txt``. Neither computes anything
the stages did not already compute, except unit conversions.
"""

from __future__ import annotations

import math
from collections import Counter

import numpy as np

from .durations import hms  # noqa: F401  (fourdmesh.report.hms: callers import it from here)
from .fabrication.gcode import weight_g
from .pattern.model import BlockKind

# Listed in this many lines at most in report.txt; report.json keeps them all.
MAX_LISTED_EDGES = 30


def c_to_f(temp_c: float) -> float:
    return temp_c * 9.0 / 5.0 + 32.0


def trigger_recipe(profile) -> dict:
    t = profile.trigger
    return {
        "water_temp_c": t.water_temp_c,
        "water_temp_f": round(c_to_f(t.water_temp_c), 1),
        "time_min": t.time_min,
        "resolidify_temp_c": t.resolidify_temp_c,
        "resolidify_temp_f": round(c_to_f(t.resolidify_temp_c), 1),
        "sugar_density_g_cm3": t.sugar_density_g_cm3,
        "glass_transition_c": profile.material.glass_transition_c,
        "material_density_g_cm3": profile.material.density_g_cm3,
    }


def infeasible_list(pattern) -> list[dict]:
    unit = "rad" if pattern.flat.method == "bending" else "mm"
    too_curved = set(pattern.params.get("too_curved_edges", []))
    rows = []
    for e in pattern.infeasible_edges:
        a, b = (int(x) for x in pattern.flat.edges[e])
        rows.append({
            "edge": int(e), "vertices": [a, b],
            "required": float(pattern.required_mm[e]), "available": float(pattern.available_mm[e]),
            "unit": unit,
            "reason": "curvature beyond the material's limit" if e in too_curved else "actuator does not fit",
        })
    return rows


def build_report(result) -> dict:
    """``result`` is a :class:`fourdmesh.design.DesignResult`."""
    pattern, profile, est = result.pattern, result.profile, result.estimate
    flat = pattern.flat
    kinds = Counter(b.kind.value for b in pattern.blocks)
    placed = result.stage_info.get("placement", {}).get("bed_extent_mm")
    if placed is None:
        from .fabrication.placement import part_extent

        placed = part_extent(result.toolpaths)
    x0, y0, x1, y1 = placed[:4]  # bead edges, as the G-code header says
    return {
        "title": result.title,
        "method": flat.method,
        "surface": result.surface_source,
        "profile": profile.name,
        "counts": {
            "vertices": int(len(flat.vertices)),
            "edges": int(len(flat.edges)),
            "stub_edges": len(pattern.params.get("stub_edges", ())),  # shorter than the beam width: not printed
            "faces": int(len(flat.faces)) if flat.faces is not None else None,
            "joints": int(kinds.get(BlockKind.JOINT.value, 0)),
            # (a join label's tab is of no edge and no vertex: not a corner)
            "corners": sum(1 for b in pattern.blocks if b.kind is BlockKind.PASSIVE and b.edge < 0 and b.vertex >= 0),
            "blocks": {k.value: int(kinds.get(k.value, 0)) for k in BlockKind},
        },
        "size_mm": {"x": round(x1 - x0, 2), "y": round(y1 - y0, 2),
                    "z": round(pattern.n_layers * pattern.layer_height_mm, 3)},
        "estimate": {
            "time_s": round(est.time_s, 1), "time": hms(est.time_s),
            "heat_up_s": round(float(getattr(est, "heat_up_s", 0.0)), 1),
            "filament_mm": round(est.filament_mm, 1),
            "filament_g": round(weight_g(profile, est.filament_mm), 1),  # as the G-code header
            "layers": est.layers, "moves": est.moves, "gcode_lines": len(result.gcode),
        },
        "parameters": _parameters(result),
        "geometry": geometry_summary(result.stage_info, pattern),
        "room": room_summary(pattern),
        "fidelity": fidelity_summary(result.stage_info),
        "layout": result.stage_info.get("layout"),
        "simulation": simulation_summary(result),
        "feasibility": {
            "feasible": bool(pattern.feasible.all()),
            "infeasible_count": int((~pattern.feasible).sum()),
            "infeasible_edges": infeasible_list(pattern),
        },
        "trigger": trigger_recipe(profile),
        "stages_s": {k: round(v, 4) for k, v in result.timings.items()},
        "stage_info": jsonable(result.stage_info),
        "notes": list(pattern.notes) + list(result.notes),
    }


def room_summary(pattern) -> dict:
    """Each edge's room for its actuator, the pattern's room fraction and the worst margin.

    Room: the beam's mean lengthwise length less its passive ends (fourdmesh.pattern.actuate); the
    margin is available less required shrink (mm) or bend (rad), < 0 where infeasible.
    """
    from .pattern.actuate import room_mm

    room = room_mm(pattern)
    l0 = pattern.flat.flat_length_mm
    printed = ~np.isin(np.arange(len(l0)), pattern.params.get("stub_edges", [])) & (l0 > 0)
    frac = room[printed] / l0[printed]
    req, avail = np.asarray(pattern.required_mm), np.asarray(pattern.available_mm)
    margin = avail - req
    acting = printed & (req > 1e-12)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(avail[acting] > 0, req[acting] / avail[acting], np.inf)
    out = {
        "fraction_mean": float(frac.mean()) if len(frac) else None,
        "fraction_min": float(frac.min()) if len(frac) else None,
        "passive_end_mm": pattern.params.get("passive_end_mm"),
        "joint_core_mm": pattern.params.get("joint_core_mm"),
        "worst_margin": float(margin[acting].min()) if acting.any() else None,
        "worst_margin_edge": int(np.flatnonzero(acting)[np.argmin(margin[acting])]) if acting.any() else None,
        "worst_ratio": float(ratio.max()) if len(ratio) else 0.0,
        "margin_unit": "rad" if pattern.flat.method == "bending" else "mm",
        "per_edge_mm": [round(float(r), 3) for r in room],
    }
    if pattern.flat.method == "bending":
        out["reachable_curvature_per_mm"] = pattern.params.get("reachable_curvature_per_mm")
    return out


def simulation_summary(result) -> dict | None:
    sim = getattr(result, "simulation", None)
    if sim is not None:
        summary = sim.summary()
        skipped = sim.load_test_error
        return {**summary, "load_test": {"skipped": skipped}} if skipped and not summary.get("load_test") else summary
    error = result.stage_info.get("simulation_error")
    if error:
        return {"error": error}
    return None  # --no-simulate


def fidelity_summary(info: dict) -> dict | None:
    fid, density = info.get("fidelity"), info.get("density")
    if fid is None:
        return None
    return {**fid, "bound_mm": density.get("max_deviation_mm") if density else None,
            "decided_by": density.get("decided_by") if density else None,
            "verdict": density.get("message") if density else None}


def geometry_summary(info: dict, pattern) -> dict:
    """The figures of the method's geometry stages the user should see (stage_info has all)."""
    surf = info.get("surface", {})
    out = {"input_vertices": surf.get("vertices"), "input_faces": surf.get("faces")}
    if "decimate" in info:
        d, f = info["decimate"], info.get("flatten", {})
        out.update(faces_before=d.get("faces_before"), faces_after=d.get("faces_after"),
                   target_faces=d.get("target_faces"),
                   edge_length_target_mm=d.get("edge_length_target_mm"),
                   mean_edge_length_mm=d.get("mean_edge_length_mm"), min_angle_deg=d.get("min_angle_deg"),
                   remeshed=d.get("remeshed"),
                   outline_deviation_mm=d.get("outline_deviation_mm"),
                   max_length_ratio=f.get("max_length_ratio"), flipped_faces=f.get("flipped_faces"),
                   conformal_max_length_ratio=f.get("conformal_max_length_ratio"))
    if "chebyshev" in info:
        c = info["chebyshev"]
        keys = ("spacing_mm", "nodes", "outline_nodes", "unplaced_nodes", "unplaced_edges", "convex_edges",
                "concave_edges", "straight_edges", "max_bend_angle_rad", "max_arc_curvature_per_mm",
                "max_principal_curvature_per_mm", "curvature_limit_per_mm", "exceeds_curvature_limit")
        out.update({k: c.get(k) for k in keys})
        # What is printed, by the actuate stage's choice (a bend too small is left porous).
        kinds = {}
        for b in pattern.blocks:
            if b.kind.value == "actuator":
                kinds[b.edge] = "convex" if b.layers[0] == 0 else "concave"
        out["convex_actuators"] = sum(1 for v in kinds.values() if v == "convex")
        out["concave_actuators"] = sum(1 for v in kinds.values() if v == "concave")
    return out


def _fmt(value, spec: str = "") -> str:
    """A figure for report.txt; a stage that did not measure it shows 'n/a'."""
    return "n/a" if value is None else format(value, spec)


def _geometry_lines(rep: dict) -> list[str]:
    g = rep.get("geometry") or {}
    lines = [f"geometry: input {_fmt(g.get('input_faces'))} triangles, {_fmt(g.get('input_vertices'))} vertices"]
    if g.get("faces_after") is not None:
        target = (f"target edge {g['edge_length_target_mm']:.1f} mm" if g.get("edge_length_target_mm") is not None
                  else f"target {_fmt(g.get('target_faces'))} triangles")
        lines.append(f"  decimated {_fmt(g['faces_before'])} -> {g['faces_after']} triangles ({target}, "
                     f"mean edge {_fmt(g['mean_edge_length_mm'], '.1f')} mm, "
                     f"smallest angle {_fmt(g['min_angle_deg'], '.1f')} deg); "
                     f"outline deviation {_fmt(g['outline_deviation_mm'], '.2f')} mm")
        if g.get("remeshed") is False:
            lines.append("  (the isotropic tidy pass would have broken the disk: plain quadric edge collapse kept)")
        if g.get("max_length_ratio") is not None:
            scp = g.get("conformal_max_length_ratio")
            lines.append(f"  flattening: flat/3D edge length up to {g['max_length_ratio']:.4f} (min exactly 1"
                         + (f"; the conformal map alone: up to {scp:.4f}" if scp is not None else "")
                         + f"), {_fmt(g['flipped_faces'])} flipped triangles")
    if g.get("spacing_mm") is not None:
        lines.append(f"  Chebyshev net at {g['spacing_mm']:.1f} mm: {_fmt(g['nodes'])} nodes "
                     f"({_fmt(g['outline_nodes'])} on the outline), {_fmt(g['unplaced_nodes'])} nodes / "
                     f"{_fmt(g['unplaced_edges'])} edges not placeable flat")
        lines.append(f"  edges: {_fmt(g['convex_edges'])} convex, {_fmt(g['concave_edges'])} concave, "
                     f"{_fmt(g['straight_edges'])} straight; actuators: {g['convex_actuators']} convex (constraint "
                     f"on top), {g['concave_actuators']} concave (constraint at the bottom)")
        verdict = "BEYOND" if g["exceeds_curvature_limit"] else "within"
        bend = g["max_bend_angle_rad"]
        lines.append(f"  curvature: surface up to {_fmt(g['max_principal_curvature_per_mm'], '.4f')}/mm, arcs up to "
                     f"{_fmt(g['max_arc_curvature_per_mm'], '.4f')}/mm -- {verdict} the bending limit "
                     f"{_fmt(g['curvature_limit_per_mm'], 'g')}/mm (profile); largest bend "
                     f"{_fmt(None if bend is None else math.degrees(bend), '.1f')} deg")
    return lines


def _parameters(result) -> dict:
    p, cal = result.pattern, result.calibration
    out = {
        "beam_width_mm": p.beam_width_mm, "beam_height_mm": p.beam_height_mm,
        "layer_height_mm": p.layer_height_mm, "layers": p.n_layers,
        "actuator_layers": p.params.get("actuator_layers"),
        "min_passive_mm": p.params.get("min_passive_mm"),
        "source": cal.source, "calibrated": cal.calibrated,
    }
    if p.flat.method == "bending":
        out["theta_rad_per_mm"] = p.params["theta_rad_per_mm"]
        out["theta_deg_per_mm"] = math.degrees(p.params["theta_rad_per_mm"])
        out["constraint_layers"] = p.params.get("constraint_layers")
        out["porous_edges"] = p.params.get("porous_edges")
    else:
        out["alpha"] = p.params["alpha"]
        out["alpha_sigma"] = getattr(cal, "alpha_sigma", None)
    return out


def jsonable(value):
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist() if value.size <= 64 else f"array{value.shape}"
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def format_report(rep: dict) -> str:
    c, s, e, par, f, t = (rep[k] for k in ("counts", "size_mm", "estimate", "parameters", "feasibility", "trigger"))
    blocks = ", ".join(f"{n} {k}" for k, n in c["blocks"].items() if n)
    lines = [
        f"fourdmesh design report: {rep['title']}",
        f"surface: {rep['surface']}",
        f"method: {rep['method']}    printer profile: {rep['profile']}",
        "",
        f"mesh: {c['vertices']} vertices, {c['edges']} edges (beams"
        + (f"; {c['stub_edges']} of them too short to print" if c.get("stub_edges") else "")
        + f"), {c['joints']} joints, {c['corners']} solid corners",
        f"blocks: {blocks}",
        f"size: {s['x']:.1f} x {s['y']:.1f} x {s['z']:.2f} mm (L x W x H)",
        f"estimated print time: {e['time']} plus about {e['heat_up_s'] / 60:.0f} min heating "
        f"({e['layers']} layers, {e['gcode_lines']} G-code lines)",
        f"filament: {e['filament_mm'] / 1000:.2f} m, {e['filament_g']:.1f} g",
        "",
        "method parameters:",
    ]
    if rep["method"] == "bending":
        lines.append(f"  theta = {par['theta_deg_per_mm']:.4f} deg/mm ({par['theta_rad_per_mm']:.5f} rad/mm) "
                     f"with {par['actuator_layers']} actuator layers + {par['constraint_layers']} constraint layers; "
                     f"{par['porous_edges']} porous passive beams")
    else:
        lines.append(f"  shrinkage ratio alpha = {par['alpha']:.3f}")
    lines += [
        f"  layer height {par['layer_height_mm']:g} mm, {par['layers']} layers; "
        f"beam {par['beam_width_mm']:g} x {par['beam_height_mm']:g} mm; min passive end {par['min_passive_mm']:g} mm",
        # calibrate's source string already says it is uncalibrated and how to calibrate.
        f"  from: {par['source']}" if par["calibrated"] or "calibrate" in par["source"]
        else f"  from: documented defaults: not calibrated -- run `fourdmesh calibrate` ({par['source']})",
        "",
    ]
    lines += _geometry_lines(rep) + [""]
    lines += _room_lines(rep) + [""]
    lines += _feasibility_lines(f)
    lines += [
        "",
        "triggering (paper, 'Triggering method'):",
        f"  submerge in water at {t['water_temp_c']:g} C ({t['water_temp_f']:.0f} F), above PLA's glass transition "
        f"({t['glass_transition_c']:g} C), for about {t['time_min']:g} min;",
        f"  keep it still until the water cools to {t['resolidify_temp_c']:g} C ({t['resolidify_temp_f']:.0f} F), "
        "where it re-solidifies.",
    ]
    if t["sugar_density_g_cm3"]:
        lines.append(f"  add sugar to bring the water to {t['sugar_density_g_cm3']:g} g/cm3 (PLA's density) "
                     "so gravity does not sag large pieces.")
    else:
        lines.append(f"  large pieces: the paper adds sugar to bring the water near the material's density "
                     f"({t['material_density_g_cm3']:g} g/cm3) against sagging "
                     "(profile trigger.sugar_density_g_cm3 is unset)")
    lines += ["", "stages: " + ", ".join(f"{k} {v:.3f} s" for k, v in rep["stages_s"].items())]
    if rep["notes"]:
        lines += ["", "notes:"] + [f"  - {n}" for n in rep["notes"]]
    return "\n".join(lines) + "\n"


def _room_lines(rep: dict) -> list[str]:
    r, fid, lay = rep.get("room") or {}, rep.get("fidelity"), rep.get("layout")
    lines = []
    if r.get("fraction_mean") is not None:
        unit = r["margin_unit"]
        margin = "n/a" if r["worst_margin"] is None else f"{r['worst_margin']:.3f} {unit} (edge {r['worst_margin_edge']})"
        lines.append(f"actuator room: {100 * r['fraction_mean']:.0f} % of the beam length on average "
                     f"(least {100 * r['fraction_min']:.0f} %; passive ends {_fmt(r['passive_end_mm'], 'g')} mm, "
                     f"joint core {_fmt(r['joint_core_mm'], '.2g')} mm); worst margin {margin}, "
                     f"worst required/available {r['worst_ratio']:.3f}")
    if lay:
        lines.append(f"shrink-budget layout: worst required/available {lay['conformal_worst_ratio']:.3f} conformal "
                     f"({lay['conformal_infeasible']} infeasible, margin {lay['conformal_margin_mm']:.2f} mm) -> "
                     f"{lay['worst_ratio']:.3f} laid out (margin {lay['margin_mm']:.2f} mm); joint angles moved "
                     f"at most {lay['max_angle_change_deg']:.1f} deg (bound {lay['angle_bound_deg']:g}), "
                     f"{lay['time_s']:.2f} s")
    reach = r.get("reachable_curvature_per_mm")
    if reach:
        lines.append(f"reachable curvature of this net: {reach['median']:.4f}/mm for a typical beam, "
                     f"{reach['min']:.4f}/mm for the weakest; the surface needs up to {reach['needed']:.4f}/mm")
    if fid:
        what = "Hausdorff distance to the beam mesh" if fid["measure"] == "hausdorff" else \
            "farthest surface point from a beam"
        lines.append(f"fidelity: {what} {fid['max_mm']:.2f} mm = {fid['max_pct_of_diagonal']:.2f} % of the "
                     f"diagonal ({fid['diagonal_mm']:.0f} mm), mean {fid['mean_mm']:.2f} mm; bound "
                     f"{_fmt(fid['bound_mm'], '.2f')} mm (--max-deviation); decided by {fid['decided_by']}")
        if fid.get("part"):  # a piece of a design in pieces: its beams against its part of the surface
            lines.append(f"  {fid['part']}")
    lines.extend(_simulation_lines(rep.get("simulation")))
    return lines


def _simulation_lines(sim: dict | None) -> list[str]:
    if sim is None:
        return ["predicted shape: not simulated (--no-simulate); `fourdmesh simulate OUTDIR` predicts it"]
    if "error" in sim:
        return [f"predicted shape: the simulation failed ({sim['error']}); "
                "run `fourdmesh simulate OUTDIR --debug` and report it"]
    out = []
    dev, pct = sim.get("deviation_mm"), sim.get("deviation_pct_of_diagonal")
    if dev:
        conv = "" if sim.get("converged") else " (NOT converged: treat as a rough guess)"
        out.append(f"predicted shape after triggering: {dev['mean']:.2f} mm mean, {dev['max']:.2f} mm max from the "
                   f"surface ({pct['mean']:.2f} / {pct['max']:.2f} % of the diagonal) after the best rigid fit"
                   f"{', mirrored' if sim.get('mirrored') else ''}{conv}")
    lt = sim.get("load_test")
    if lt and lt.get("skipped"):
        out.append(f"load test: not run ({lt['skipped']}); `fourdmesh simulate OUTDIR` with other --support/--at")
    elif lt:
        out.append(f"load test: {lt['load_n']:g} N at the {lt['at']} on {lt['support']} supports moves it "
                   f"{lt['max_displacement_mm']:.2f} mm, highest stress {lt['max_stress_mpa']:.2f} MPa, "
                   f"safety factor {lt['safety_factor']:.1f} (`fourdmesh simulate` for other loads)")
    return out



def _feasibility_lines(f: dict) -> list[str]:
    if f["feasible"]:
        return ["feasibility: every edge can reach its target"]
    rows = f["infeasible_edges"]
    out = [f"feasibility: {f['infeasible_count']} INFEASIBLE edges (required vs available):"]
    for r in rows[:MAX_LISTED_EDGES]:
        out.append(f"  edge {r['edge']} ({r['vertices'][0]}-{r['vertices'][1]}): needs {r['required']:.3f} "
                   f"{r['unit']}, has {r['available']:.3f} {r['unit']} ({r['reason']})")
    if len(rows) > MAX_LISTED_EDGES:
        out.append(f"  ... and {len(rows) - MAX_LISTED_EDGES} more (all in report.json)")
    return out
