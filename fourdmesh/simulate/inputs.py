"""A pattern for the simulation, from the in-memory Pattern or from a design's pattern.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..errors import UserError
from .model import PatternInput, Segment


def _span(outline, p0, u) -> tuple[float, float]:
    s = (np.asarray(outline, dtype=float) - p0) @ u
    return float(s.min()), float(s.max())


def _segments(blocks, p0, u, l0, end_density, method) -> list[Segment]:
    """Blocks of one beam (kind, outline, layers, density) -> segments along it, joints at the ends.

    A bending actuator shares its span with its constraint block: the constraint's layers say
    which side is on top.
    """
    spans: dict[tuple[float, float], dict] = {}
    for kind, outline, layers, density in blocks:
        s0, s1 = _span(outline, p0, u)
        key = (round(s0, 6), round(s1, 6))
        spans.setdefault(key, {})[kind] = (layers, density)
    segs = []
    for (s0, s1), kinds in sorted(spans.items()):
        if "actuator" in kinds:
            sign = 0
            if method == "bending":
                con = kinds.get("constraint")
                act_layers = kinds["actuator"][0]
                if con is not None:
                    sign = 1 if con[0][0] >= act_layers[1] else -1  # constraint above the actuator layers
            segs.append(Segment("actuator", s0, s1, 1.0, sign))
        elif "porous" in kinds:
            segs.append(Segment("porous", s0, s1, float(kinds["porous"][1])))
        else:
            segs.append(Segment("passive", s0, s1, 1.0))
    if not segs:
        return []
    out = []
    if segs[0].s0 > 1e-6:
        out.append(Segment("joint", 0.0, segs[0].s0, end_density[0]))
    out.extend(segs)
    if l0 - segs[-1].s1 > 1e-6:
        out.append(Segment("joint", segs[-1].s1, l0, end_density[1]))
    return out


def _vertex_density(vertex_blocks, n, default) -> np.ndarray:
    """Infill of the joint at each vertex: the joint block's density, 1 for a solid corner."""
    dens = np.full(n, default)
    for v, kind, density in vertex_blocks:
        if 0 <= v < n:
            dens[v] = float(density) if kind == "joint" else 1.0
    return dens


def from_pattern(pattern) -> PatternInput:
    """The in-memory Pattern of ``fourdmesh.design.run_design``."""
    flat = pattern.flat
    v = np.asarray(flat.vertices, dtype=float)
    edges = np.asarray(flat.edges, dtype=int)
    by_edge: dict[int, list] = {}
    vblocks = []
    jd = 0.5
    for b in pattern.blocks:
        kind = getattr(b.kind, "value", b.kind)
        if b.edge >= 0:
            by_edge.setdefault(b.edge, []).append((kind, b.outline, tuple(b.layers), b.density))
        else:
            vblocks.append((b.vertex, kind, b.density))
        if kind in ("joint", "porous"):
            jd = b.density
    return _build(flat.method, v, edges, by_edge, vblocks, pattern.beam_width_mm, pattern.beam_height_mm,
                  pattern.params, flat.vertices_3d, np.asarray(pattern.feasible, dtype=bool), jd)


def from_json(data: dict, where: str = "pattern.json") -> PatternInput:
    """pattern.json as ``fourdmesh design`` writes it."""
    try:
        v = np.asarray(data["vertices"], dtype=float).reshape(-1, 2)
        rows = data["edges"]
        edges = np.asarray([r["vertices"] for r in rows], dtype=int).reshape(-1, 2)
        by_edge = {int(r["index"]): [(b["kind"], b["outline"], tuple(b["layers"]), float(b.get("density", 1.0)))
                                     for b in r.get("blocks", [])] for r in rows}
        vblocks = [(int(b["vertex"]), b["kind"], float(b.get("density", 1.0))) for b in data.get("vertex_blocks", [])]
        v3 = data.get("vertices_3d")
        v3 = None if v3 is None else np.asarray(v3, dtype=float).reshape(-1, 3)
        feasible = np.asarray([bool(r.get("feasible", True)) for r in rows])
        jd = next((b[2] for b in vblocks if b[1] == "joint"), 0.5)
        return _build(data["method"], v, edges, by_edge, vblocks, float(data["beam_width_mm"]),
                      float(data["beam_height_mm"]), data.get("params", {}), v3, feasible, jd)
    except (KeyError, TypeError, ValueError, IndexError) as exc:
        raise UserError(f"{where}: not a fourdmesh pattern ({type(exc).__name__}: {exc}); "
                        "run `fourdmesh design` again to rewrite it") from None


def read_pattern_json(path) -> tuple[PatternInput, dict]:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise UserError(f"{path}: no such file; give the folder `fourdmesh design -o` wrote") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: cannot read it as JSON ({exc}); run `fourdmesh design` again") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: not a fourdmesh pattern (a JSON object expected)")
    return from_json(data, str(path)), data


def _build(method, v, edges, by_edge, vblocks, width, height, params, v3, feasible, jd) -> PatternInput:
    if method not in ("shrinkage", "bending"):
        raise UserError(f"pattern method {method!r} is neither shrinkage nor bending")
    if len(edges) and (edges.min() < 0 or edges.max() >= len(v)):
        raise UserError("pattern edges name vertices that do not exist")
    if v3 is not None and len(v3) != len(v):
        v3 = None
    vdens = _vertex_density(vblocks, len(v), jd)
    segments = []
    for e, (a, b) in enumerate(edges):
        p0, p1 = v[a], v[b]
        l0 = float(np.hypot(*(p1 - p0)))
        u = (p1 - p0) / l0 if l0 > 0 else np.array([1.0, 0.0])
        segments.append(_segments(by_edge.get(e, []), p0, u, l0, (vdens[a], vdens[b]), method))
    alpha = params.get("alpha")
    theta = params.get("theta_rad_per_mm")
    if method == "shrinkage" and alpha is None:
        raise UserError("shrinkage pattern without its shrinkage ratio (params.alpha)")
    if method == "bending" and theta is None:
        raise UserError("bending pattern without its bending rate (params.theta_rad_per_mm)")
    return PatternInput(method=method, vertices=v, edges=edges, segments=segments, beam_width_mm=width,
                        beam_height_mm=height, alpha=None if alpha is None else float(alpha),
                        theta_rad_per_mm=None if theta is None else float(theta), vertices_3d=v3,
                        feasible=feasible, joint_density=float(jd))
