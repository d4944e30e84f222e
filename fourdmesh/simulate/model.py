"""The printed pattern as a rod network: beams cut into elements, joints, actuators.

Every edge of the pattern is a beam of ``w x h`` PLA along its flat axis, cut where its
blocks change (``joint region | passive | actuator | passive | joint region``) and the
actuator further into elements of at most :data:`MAX_ELEMENT_RAD` of rest bend. The pattern's
vertices are the joint nodes (model nodes ``0..n-1``, in pattern.json order); every beam end
is fastened rigidly to its joint node's frame.

* Joints: the part of each beam inside its joint block (from the vertex to where the beam's
  own blocks start) is a zone of the joint's infill density ``rho`` (profile
  ``process.joint_density``, 0.5 by default), with ``E`` and ``G`` scaled by ``rho`` -- the
  rule of mixtures of a rectilinear infill (a deliberate simplification: it makes porous
  joints and porous beams softer in proportion to their material, not by a lattice law).
  Vertices joined by two beams carry a solid corner block, so there ``rho = 1``.
  As printed, the beams' mitred ends also meet each other on the bisectors and fuse there
  (2.5 mm of seam a side at a bending net's crossing, 4-6 mm in a shrinkage net), so the
  crossing is solid round its porous core: no free hinge in any direction. This model (a rigid
  node, the core's zone at ``rho``, the rest of the beam solid) is, if anything, a little softer
  than that crossing. A joint that turns freely is a different print (test_simulate_patterns).
  A zone too short for an element of its own shares one with its neighbour, and that element
  is a *stepped* beam: its axial and twist compliances add (``L / rho``), and its end-rotation
  stiffness is the exact one of the stepped section (:mod:`.rods`), so a soft zone at a beam's
  end keeps the partial hinge it is -- smearing its compliance along the element would not.
* Shrinkage actuators: the printed actuator span ``l`` is given the rest length ``alpha l``
  (the calibrated shrinkage ratio), so a feasible edge's rest length is ``l0 - (1 - alpha) l =
  l1``. An infeasible edge enters with its printed (clipped) actuator span: what it can reach.
* Bending actuators: the actuator span gets the rest curvature ``theta`` (calibrated rad/mm),
  convex seen from above when its constraint layers are on top (fourdmesh/pattern/actuate.py), concave
  when they are at the bottom; the arc keeps its length. Porous beams are rods of density ``rho``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .rods import ElementData

# Default PLA, the paper's figures (Structural Simulation: 3.5 GPa, 0.36) and a typical
# tensile strength; used when the profile's material does not give its own.
PLA_E_MPA = 3500.0
PLA_NU = 0.36
PLA_STRENGTH_MPA = 50.0

# The most rest bend one element may carry: its slopes relative to the chord stay small.
MAX_ELEMENT_RAD = 0.15

# Shorter pieces of a beam join their neighbour (see _pieces).
MIN_ELEMENT_MM = 1.0


@dataclass(frozen=True)
class Material:
    e_mpa: float = PLA_E_MPA
    nu: float = PLA_NU
    strength_mpa: float = PLA_STRENGTH_MPA
    density_g_cm3: float = 1.24
    source: str = "PLA defaults (3.5 GPa, 0.36, 50 MPa)"

    @property
    def g_mpa(self) -> float:
        return self.e_mpa / (2.0 * (1.0 + self.nu))


def material_from_profile(profile) -> Material:
    """E, nu and strength from the profile's material where it has them, else PLA's."""
    mat = getattr(profile, "material", None)
    if mat is None:
        return Material()
    names = {"e_mpa": ("youngs_modulus_mpa", "e_mpa", "elastic_modulus_mpa"),
             "nu": ("poisson_ratio", "nu"), "strength_mpa": ("tensile_strength_mpa", "strength_mpa")}
    found, values = [], {}
    for key, options in names.items():
        for opt in options:
            v = getattr(mat, opt, None)
            if v is not None:
                values[key] = float(v)
                found.append(opt)
                break
    density = float(getattr(mat, "density_g_cm3", 1.24) or 1.24)
    source = (f"profile material {getattr(mat, 'name', '')}: " + ", ".join(found)) if found else \
        f"PLA defaults (3.5 GPa, 0.36, 50 MPa); the profile's material {getattr(mat, 'name', '')} gives none"
    return Material(**values, density_g_cm3=density, source=source)


@dataclass(frozen=True)
class Segment:
    kind: str  # "joint" | "passive" | "actuator" | "porous" | "stub"
    s0: float  # mm along the flat beam from its first vertex
    s1: float
    density: float = 1.0
    bend_sign: int = 0  # bending actuator: +1 constraint on top (convex from above), -1 at the bottom


@dataclass
class PatternInput:
    """What the model needs of a pattern, from a Pattern or from pattern.json alike."""

    method: str
    vertices: np.ndarray  # (n, 2)
    edges: np.ndarray  # (m, 2)
    segments: list[list[Segment]]  # per edge, ordered along it
    beam_width_mm: float
    beam_height_mm: float
    alpha: float | None = None
    theta_rad_per_mm: float | None = None
    vertices_3d: np.ndarray | None = None
    feasible: np.ndarray | None = None
    joint_density: float = 0.5


@dataclass
class RodModel:
    """The rod network: node positions, elements and how each element's rest state ramps."""

    nodes: np.ndarray  # (N, 3) flat start, mm
    el: ElementData
    arc_mm: np.ndarray  # (m,) flat (arc) length of each element
    rest_len_mm: np.ndarray  # (m,) rest length along the arc at full actuation
    rest_bend_rad: np.ndarray  # (m,) rest bend of the element about its width axis (+: convex from above)
    edge: np.ndarray  # (m,) pattern edge of each element, -1 for none
    width_mm: np.ndarray  # (m,)
    height_mm: np.ndarray  # (m,)
    density: np.ndarray  # (m,) infill fraction, as stiffness sees it (L / sum of L_k / rho_k)
    n_vertices: int  # model nodes 0..n_vertices-1 are the pattern's vertices
    material: Material = field(default_factory=Material)
    node_edge: np.ndarray | None = None  # (N,) the edge an inner beam node lies on, -1 at vertices
    node_frac: np.ndarray | None = None  # (N,) where along that edge, 0..1 from its first vertex
    node_rest_frac: np.ndarray | None = None  # (N,) the same at full actuation (rest lengths)
    pattern_edges: np.ndarray | None = None  # (E, 2) the pattern's edges (vertex nodes)
    solid_fraction: np.ndarray | None = None  # (m,) material per volume (sum of L_k rho_k / L): weight
    # (m,) rest twist of each element about its axis (rad), none printed today: what a pattern
    # would need to encode its target's geodesic torsion (see encode.py)
    rest_twist_rad: np.ndarray | None = None

    def rest(self, lam: float) -> np.ndarray:
        """(m, 6) rest values of the raw strains at actuation fraction ``lam`` in [0, 1]."""
        m = len(self.arc_mm)
        arc = self.arc_mm + lam * (self.rest_len_mm - self.arc_mm)
        half = 0.5 * lam * self.rest_bend_rad
        rest = np.zeros((m, 6))
        rest[:, 0] = arc * np.sinc(half / math.pi)  # the chord of an arc of that length and bend
        # Convex seen from above: the beam leaves its first end rising above the chord.
        rest[:, 1] = half
        rest[:, 2] = -half
        if self.rest_twist_rad is not None:
            rest[:, 5] = lam * self.rest_twist_rad
        return rest

    @property
    def flat_in_plane(self) -> bool:
        return bool(np.all(self.nodes[:, 2] == 0.0))


def section(width_mm, height_mm):
    """A, I about the width axis (bending out of the plane), I about the height axis, J."""
    w, h = np.asarray(width_mm, float), np.asarray(height_mm, float)
    a = w * h
    i_n = w * h**3 / 12.0
    i_b = h * w**3 / 12.0
    big, small = np.maximum(w, h), np.minimum(w, h)
    # Saint-Venant torsion constant of a rectangle (Roark, Table 10.7, case 4).
    j = big * small**3 * (1.0 / 3.0 - 0.21 * (small / big) * (1.0 - (small / big) ** 4 / 12.0))
    return a, i_n, i_b, j


def build_chain_model(points, width_mm, height_mm, *, up=(0.0, 0.0, 1.0), material=None,
                      rest_bend_rad_per_mm=0.0, shrink_to=1.0) -> RodModel:
    """A single straight rod through ``points`` (k, 3): closed-form tests and examples."""
    pts = np.asarray(points, dtype=float)
    conn = np.column_stack([np.arange(len(pts) - 1), np.arange(1, len(pts))])
    arc = np.linalg.norm(pts[1:] - pts[:-1], axis=1)
    m = len(conn)
    return _assemble(pts, conn, arc, arc * shrink_to, arc * rest_bend_rad_per_mm, -np.ones(m, int),
                     np.full(m, float(width_mm)), np.full(m, float(height_mm)), [[(a, 1.0)] for a in arc],
                     np.tile(np.asarray(up, float), (m, 1)), len(pts), material or Material())


def build_model(pat: PatternInput, material: Material | None = None, *,
                max_element_rad: float = MAX_ELEMENT_RAD, min_element_mm: float = MIN_ELEMENT_MM,
                pieces_per_beam: int = 2) -> RodModel:
    """The rod network of a pattern, flat at z = 0 (its start before triggering)."""
    material = material or Material()
    v2 = np.asarray(pat.vertices, dtype=float)
    nodes = [np.column_stack([v2, np.zeros(len(v2))])]
    count = len(v2)
    conn, arc, rest_len, bend, edge, dens = [], [], [], [], [], []
    node_edge, node_frac, rest_frac = [np.full(len(v2), -1)], [np.zeros(len(v2))], [np.zeros(len(v2))]
    for e, (a, b) in enumerate(np.asarray(pat.edges, dtype=int)):
        p0, p1 = v2[a], v2[b]
        l0 = float(np.hypot(*(p1 - p0)))
        if l0 <= 1e-9:
            continue
        u = (p1 - p0) / l0
        pieces = _pieces(pat, pat.segments[e], l0, max_element_rad, min_element_mm, pieces_per_beam)
        lengths = np.array([q[0] for q in pieces])
        cuts = np.r_[0.0, np.cumsum(lengths)] * (l0 / lengths.sum())  # absorb rounding of the block ends
        inner = cuts[1:-1]
        ids = [a] + list(range(count, count + len(inner))) + [b]
        if len(inner):
            pts = p0 + np.outer(inner, u)
            nodes.append(np.column_stack([pts, np.zeros(len(inner))]))
            node_edge.append(np.full(len(inner), e))
            node_frac.append(inner / l0)
            run = np.cumsum([q[1] for q in pieces])
            rest_frac.append(run[:-1] / run[-1])
            count += len(inner)
        for k, (length, rest, bnd, parts) in enumerate(pieces):
            conn.append((ids[k], ids[k + 1]))
            arc.append(cuts[k + 1] - cuts[k])
            rest_len.append(rest * (cuts[k + 1] - cuts[k]) / length)
            bend.append(bnd)
            edge.append(e)
            dens.append(parts)
    x = np.vstack(nodes)
    conn = np.asarray(conn, dtype=np.int64).reshape(-1, 2)
    m = len(conn)
    model = _assemble(x, conn, np.asarray(arc), np.asarray(rest_len), np.asarray(bend), np.asarray(edge),
                      np.full(m, pat.beam_width_mm), np.full(m, pat.beam_height_mm), dens,
                      np.tile([0.0, 0.0, 1.0], (m, 1)), len(v2), material)
    model.node_edge = np.concatenate(node_edge)
    model.node_frac = np.concatenate(node_frac)
    model.node_rest_frac = np.concatenate(rest_frac)
    model.pattern_edges = np.asarray(pat.edges, dtype=int).reshape(-1, 2)
    return model


def _series(a, b, min_len: float = 0.0):
    """Two consecutive pieces as one: lengths, rest lengths and bends add; the zones (length,
    density) follow one another, so the element is a stepped beam (see _assemble)."""
    length = a[0] + b[0]
    return [length, a[1] + b[1], a[2] + b[2], a[3] + b[3], length < min_len]


def _slice_parts(parts, lo: float, hi: float):
    """The zones of a piece between lo and hi mm from its start."""
    out, s = [], 0.0
    for length, rho in parts:
        a, b = max(s, lo), min(s + length, hi)
        if b > a + 1e-12:
            out.append((b - a, rho))
        s += length
    return out


def _pieces(pat: PatternInput, segments: list[Segment], l0: float, max_rad: float, min_len: float,
            pieces_per_beam: int = 3):
    """The elements of one beam: (length, rest length, rest bend, zones) each, in order; zones are
    (length, density) along the element.

    A joint region joins the piece next to it (in series: lengths and rest changes add, its
    zone stays at the end it is printed at), as does any piece under ``min_len`` (a sliver of a block
    would make one element far stiffer than the rest and the Newton systems ill-conditioned).
    Bending actuators are then cut so that no element carries more than ``max_rad`` of bend.
    """
    raw = []
    for seg in segments:
        length = seg.s1 - seg.s0
        if length <= 1e-9:
            continue
        rest = length * (pat.alpha if seg.kind == "actuator" and pat.method == "shrinkage" else 1.0)
        bnd = (length * pat.theta_rad_per_mm * seg.bend_sign
               if seg.kind == "actuator" and pat.method == "bending" and pat.theta_rad_per_mm else 0.0)
        raw.append([length, rest, bnd, [(length, float(seg.density))], seg.kind == "joint" or length < min_len])
    if not raw:  # nothing printed (a stub): the beam is part of its joints
        return [(l0, l0, 0.0, [(l0, 1.0)])]
    while len(raw) > 1 and any(q[4] for q in raw):
        i = next(k for k, q in enumerate(raw) if q[4])
        j = i + 1 if i + 1 < len(raw) and (i == 0 or not raw[i + 1][4] or raw[i - 1][4]) else i - 1
        if i == len(raw) - 1:
            j = i - 1
        raw[min(i, j):max(i, j) + 1] = [_series(raw[min(i, j)], raw[max(i, j)], min_len)]
    if pieces_per_beam == 2 and len(raw) == 3 and not any(q[2] for q in raw):
        # Passive | actuator | passive as two elements, each with half the actuator (in series).
        a = raw[1]
        half = [a[0] / 2, a[1] / 2, 0.0, _slice_parts(a[3], 0.0, a[0] / 2), False]
        raw = [_series(raw[0], half), _series(half, raw[2])]
    out = []
    for length, rest, bnd, parts, _ in raw:
        n = max(1, math.ceil(abs(bnd) / max_rad - 1e-9))
        step = length / n
        out.extend((step, rest / n, bnd / n, _slice_parts(parts, k * step, (k + 1) * step)) for k in range(n))
    return out


def _stepped(parts_per_element, arc):
    """Per element: compliance factor sum(L_k / rho_k) / L, solid fraction, and the flexibility
    integrals of its end rotations, each zone's weighted by 1 / rho (see rods.py)."""
    m = len(parts_per_element)
    idx, lo, hi, inv_rho, rho = [], [], [], [], []
    for i, parts in enumerate(parts_per_element):
        total = sum(p[0] for p in parts)
        s = 0.0
        for length, r in parts:
            idx.append(i)
            lo.append(s / total)
            s += length
            hi.append(s / total)
            inv_rho.append(1.0 / r)
            rho.append(r)
    idx, lo, hi, w, rho = (np.asarray(v) for v in (idx, lo, hi, inv_rho, rho))
    dx = hi - lo
    f11 = ((1 - lo) ** 3 - (1 - hi) ** 3) / 3
    f22 = (hi**3 - lo**3) / 3
    f12 = -((hi**2 - lo**2) / 2 - (hi**3 - lo**3) / 3)
    comp = np.bincount(idx, weights=w * dx, minlength=m)
    solid = np.bincount(idx, weights=rho * dx, minlength=m)
    flex = np.stack([np.bincount(idx, weights=w * f, minlength=m) for f in (f11, f12, f22)], axis=1)
    return comp, solid, flex


def _end_stiffness(ei_over_l, flex):
    """Inverse of the 2x2 flexibility (L/EI) [[f11, f12], [f12, f22]]: K11, K12, K22."""
    f11, f12, f22 = flex.T
    det = f11 * f22 - f12**2
    return ei_over_l[:, None] * np.column_stack([f22 / det, -f12 / det, f11 / det])


def _assemble(x, conn, arc, rest_len, bend, edge, width, height, parts, up, n_vertices, material) -> RodModel:
    """``parts``: per element, its zones (length, density) from its first node to its second, or
    one density per element (uniform elements)."""
    if isinstance(parts, np.ndarray):
        parts = [[(a, float(r))] for a, r in zip(arc, parts)]
    d = x[conn[:, 1]] - x[conn[:, 0]]
    t = d / np.linalg.norm(d, axis=1)[:, None]
    n = up - np.einsum("ij,ij->i", up, t)[:, None] * t
    n /= np.linalg.norm(n, axis=1)[:, None]
    b = np.cross(t, n)
    a_, i_n, i_b, j = section(width, height)
    comp, solid, flex = _stepped(parts, arc)
    E, G = material.e_mpa / comp, material.g_mpa / comp  # zones in series: compliances add
    el = ElementData(conn, np.stack([n, n], axis=1), np.stack([b, b], axis=1),
                     E * a_ / arc, _end_stiffness(material.e_mpa * i_n / arc, flex),
                     _end_stiffness(material.e_mpa * i_b / arc, flex), G * j / arc)
    return RodModel(nodes=x, el=el, arc_mm=arc, rest_len_mm=rest_len, rest_bend_rad=bend, edge=edge,
                    width_mm=width, height_mm=height, density=1.0 / comp, n_vertices=n_vertices,
                    material=material, solid_fraction=solid)
