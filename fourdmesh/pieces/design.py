"""Designs in several pieces: split, lay out each piece on its own, join along the cuts.

::

    surface -> (shrinkage) decimate --------------\\
            -> (bending)  Chebyshev net of the whole +-> split.partition (fewest pieces that fit)
            -> per piece: flatten (shrinkage: its own conformal map) -> orient -> actuate
               -> joins.halve_cut_beams -> joins.add_labels -> toolpaths -> place -> G-code

The shrinkage method flattens every piece on its own, so each piece's distortion (and
shrinkage) is that of a smaller, flatter surface; the cut edges' 3D lengths are shared, and
each half shrinks to it (paper: "contiguous meshes will have identical interface outlines
after transformation"). The bending method cuts the one net of the whole surface along net
edges, so the halves of a cut beam are the same beam in both pieces (paper: "split the
pattern into segments with flattened mesh edges ... join them together before triggering").

:func:`design` is what the CLI calls: one piece when it fits (a plain DesignResult, written as
today), pieces when it does not or when asked. Output writing is in :mod:`fourdmesh.pieces.outputs`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from ..errors import UserError
from .beds import BedPlan, back_end, pack_beds
from .search import Plan
from .split import Partition, edge_pieces, face_edges, fits_rectangle, loose_edges, partition, reach_vertices


# Cutting for feasibility (not size) stops at this many pieces: past it the cause is rarely the
# curvature (short edges, the calibration) and each try costs a flattening of every piece.
MAX_FEASIBILITY_PIECES = 6


class TooLarge(UserError):
    """The one-piece pattern does not fit the bed (design.refuse_oversize): design it in pieces."""


@dataclass
class Piece:
    name: str
    faces: np.ndarray  # indices into the whole mesh's faces
    edge_of_whole: np.ndarray  # (m,) whole-mesh edge index of each of the piece's edges
    cut: np.ndarray  # (m,) bool: edge on a cut (printed as a half beam)
    result: object  # fourdmesh.design.DesignResult
    labels: dict[int, int] = field(default_factory=dict)  # piece edge -> join label
    label_fits: dict[int, bool] = field(default_factory=dict)
    bed: int = 1
    fidelity: object = None  # fourdmesh.pattern.fidelity.Fidelity of its beams to its part of the surface


@dataclass
class Join:
    label: int
    a: tuple[int, int]  # (piece index, piece edge index)
    b: tuple[int, int]
    length_after_mm: tuple[float, float]
    target_mm: float  # the 3D length (shrinkage) / arc length (bending) both should reach

    @property
    def mismatch(self) -> float:
        x, y = self.length_after_mm
        return abs(x - y) / max(min(x, y), 1e-12)


@dataclass
class PiecesResult:
    options: object
    profile: object
    title: str
    surface_source: str
    method: str
    vertices_3d: np.ndarray  # the whole mesh the pieces were cut from (input coordinates)
    faces: np.ndarray
    edges: np.ndarray
    partition: Partition
    pieces: list[Piece]
    joins: list[Join]
    notes: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    reason: str = ""
    beds: list[BedPlan] = field(default_factory=list)
    fidelity: object = None  # fourdmesh.pattern.fidelity.Fidelity of the whole mesh / net the pieces make
    bound_mm: float | None = None  # the fidelity bound (--max-deviation) it is held to
    length_mm: float = 0.0  # the beam length (net spacing) chosen
    tried: list[str] = field(default_factory=list)  # the lengths the search tried, and what each gave

    @property
    def feasible(self) -> bool:
        return all(p.result.feasible for p in self.pieces)

    @property
    def max_mismatch(self) -> float:
        return max((j.mismatch for j in self.joins), default=0.0)


# -- entry point ---------------------------------------------------------------------------------

def design(surface_or_path, options, profile, *, pieces: int | None = None, max_piece=None, progress=None):
    """One piece when it fits and nothing else is asked (a DesignResult); else a PiecesResult."""
    from ..design import run_design

    if max_piece is not None and not isinstance(max_piece, tuple):
        from .split import parse_size

        max_piece = parse_size(max_piece)
    if pieces is not None and pieces < 1:
        raise UserError(f"--pieces {pieces}: give a count of at least 1")
    if pieces == 1 or (pieces is None and max_piece is None):
        try:
            result = run_design(surface_or_path, options, profile, progress=progress)
        except TooLarge as exc:
            if pieces == 1:
                raise
            reason = str(exc).split(";")[0]
        except UserError as exc:
            # No density of one piece is feasible within the fidelity bound (density.DesignRefused):
            # smaller shrinkage pieces have flatter maps. A bending net's curvature limit is the
            # same in any piece, so that refusal stands.
            verdict = getattr(exc, "verdict", None)
            if verdict is None or pieces == 1 or options.method != "shrinkage" or \
                    verdict.decided_by in ("curvature limit", "shortest beam"):
                raise
            reason = f"one piece is refused ({verdict.decided_by}): {verdict.message.split(' -- ')[0]}"
        else:
            reason = _split_for_feasibility(result)
            if pieces == 1 or not reason:
                return result
        return design_pieces(surface_or_path, options, profile, max_piece=max_piece, reason=reason)
    return design_pieces(surface_or_path, options, profile, pieces=pieces, max_piece=max_piece,
                         reason=f"--pieces {pieces}" if pieces else f"--max-piece {max_piece[0]:g}x{max_piece[1]:g}")


def _split_for_feasibility(result) -> str:
    """Why a one-piece design should be split although it fits the bed, or ''.

    Shrinkage: an edge the flattening stretches beyond 1/alpha cannot be taken back even by a
    beam that is all actuator; a smaller piece has a flatter map (the paper's chair "reduced the
    overall shrinkage rate in both pieces").
    """
    if result.feasible or result.pattern.flat.method != "shrinkage":
        return ""
    flat, alpha = result.pattern.flat, result.pattern.params.get("alpha")
    with np.errstate(divide="ignore", invalid="ignore"):
        worst = float(np.nanmax(flat.flat_length_mm / flat.target_length_mm))
    if alpha and worst > 1.0 / alpha:
        return f"one piece stretches edges to l0/l1 = {worst:.3f}, beyond 1/alpha = {1 / alpha:.3f}"
    return ""


def design_pieces(surface_or_path, options, profile, *, pieces: int | None = None, max_piece=None,
                  reason: str = "") -> PiecesResult:
    """The fewest (or ``pieces``) pieces that fit and are feasible, at a beam length (net spacing)
    whose whole mesh (net) is within the fidelity bound: :mod:`fourdmesh.pieces.search` says
    which lengths are tried and which wins."""
    from ..pattern.density import FINER_FACTORS, SEARCH_FACTORS
    from .search import PREFER, search_lengths
    from ..design import resolve_surface
    from ..pattern.fidelity import max_deviation_mm
    from ..mesh.decimation import default_edge_length_mm, prepare_decimation
    from ..mesh.topology import check_open_disk

    options.check(profile)
    t0 = time.perf_counter()
    surface = resolve_surface(surface_or_path, options.units)
    check_open_disk(surface)
    bound = max_deviation_mm(options.max_deviation, options.method, surface.vertices)
    if options.method == "shrinkage":
        given = options.edge_length_mm is not None or options.faces is not None
        base = default_edge_length_mm(surface)
        lengths = [options.edge_length_mm] if given else [base * f for f in SEARCH_FACTORS]
        finer = [] if given else [base * f for f in FINER_FACTORS if base * f >= 2 * options.beam_width_mm]
        prepared = prepare_decimation(surface)  # checked and measured once for every length tried

        def plan_at(length, cap):
            return _shrinkage_try(surface, length, options, profile, pieces, max_piece, None if given else bound,
                                  prepared=prepared, max_pieces=cap)
    else:
        given = options.net_spacing_mm is not None
        lengths = [options.net_spacing_mm] if given else _spacings(surface, options, profile, SEARCH_FACTORS)
        finer = []

        def plan_at(length, cap):
            return _bending_try(surface, length, options, profile, pieces, max_piece, None if given else bound)
    cap = MAX_FEASIBILITY_PIECES if (pieces is None and options.method == "shrinkage") else None
    mode = PREFER if (pieces is None and options.method == "shrinkage") else "first"
    found = search_lengths(lengths, finer, plan_at, bound, mode=mode, max_pieces=cap)
    tried, error = found.tried, found.error
    if found.plan is None:
        if given and error is not None:
            raise error
        shown = tried if len(tried) <= 3 else [tried[0], "...", tried[-1]]
        # The one-piece verdict (what alpha or deviation one piece would need) is the user's other
        # way out: keep it in the line rather than replace it.
        one_piece = f"; {reason}" if reason else ""
        raise UserError(f"no beam length within the fidelity bound ({bound:.2f} mm) cuts the surface into pieces "
                        f"that each fit and are feasible ({'; '.join(shown)}); give --pieces N, a larger "
                        f"--max-piece or --max-deviation, or a larger printer{one_piece}")
    out = found.plan.build()
    out.reason, out.bound_mm = reason, bound
    from .fidelity import piece_info

    for pc in out.pieces:  # each piece's report says how far its beams are from its part of the surface
        pc.result.stage_info.update(piece_info(pc.fidelity, out.fidelity, bound, pc.name, len(out.pieces)))
    if len(tried) > 1:
        rule = "the first feasible length" if mode == "first" else f"fewest pieces, then the {mode} feasible length"
        out.notes.append(f"beam length searched within the fidelity bound ({rule}): " + "; ".join(tried)
                         + f"; chose {out.length_mm:.1f} mm")
    out.tried = tried
    out.timings["total"] = time.perf_counter() - t0
    return out


def _spacings(surface, options, profile, factors) -> list[float]:
    from ..design import bending_parameters
    from ..flatten.chebyshev import spacing_range_mm

    cal = bending_parameters(profile, options)
    finest, widest = spacing_range_mm(surface, theta_max=max(t for _, t in cal.points),
                                      beam_width_mm=options.beam_width_mm, profile=profile)
    return sorted({math.floor(min(finest * f, widest) * 1000) / 1000 for f in factors})


def _limits(profile, max_piece) -> tuple[float, float]:
    x0, y0, x1, y1 = profile.printable_xy_mm
    w, h = x1 - x0, y1 - y0
    if max_piece is not None:
        mw, mh = sorted(max_piece, reverse=True)
        w, h = (min(w, mw), min(h, mh)) if w >= h else (min(w, mh), min(h, mw))
    return w, h


def _fit_margin(options, profile) -> float:
    # Beads reach half a beam beyond the outermost vertices, joints a little more.
    return options.beam_width_mm / 2 + profile.process.line_width_mm


# -- shrinkage ---------------------------------------------------------------------------------------

def _shrinkage_try(surface, length, options, profile, pieces, max_piece, bound, *,
                   prepared=None, max_pieces=MAX_FEASIBILITY_PIECES):
    from ..design import actuate_with_calibration, shrinkage_parameters
    from ..flatten.layout import budget_layout
    from ..flatten.shrinkage import flatten_shrinkage
    from ..mesh.decimation import decimate
    from ..mesh.surface import Surface

    cal = shrinkage_parameters(profile, options)
    from .fidelity import ShrinkageMeasure

    mesh, _ = decimate(surface, edge_length_mm=length, faces=options.faces, prepared=prepared)
    measure = ShrinkageMeasure(surface, mesh)  # the pieces joined are this mesh
    fid = measure.whole
    if bound is not None and fid.max_mm > bound:
        return None
    V, F = mesh.vertices, mesh.faces
    W, H = _limits(profile, max_piece)
    margin = _fit_margin(options, profile)
    cache: dict[bytes, tuple] = {}

    def flat_of(idx: np.ndarray):
        key = np.sort(idx).tobytes()
        if key not in cache:
            used, local = np.unique(F[idx], return_inverse=True)
            sub = Surface(V[used], local.reshape(-1, 3), f"{mesh.source} piece")
            # As one piece is laid out (design): SCP, then the shrink-budget layout.
            laid, _ = budget_layout(flatten_shrinkage(sub), sub.faces, cal.alpha, options.beam_width_mm, profile)
            cache[key] = (laid, used)
        return cache[key]

    def actuate(flat):
        return actuate_with_calibration(flat, cal, options, profile)

    def fits(idx: np.ndarray) -> bool:
        flat, _ = flat_of(idx)
        return fits_rectangle(flat.vertices, W, H, margin) and bool(actuate(flat).feasible.all())

    part = partition(V, F, pieces=pieces, fits=None if pieces else fits, max_pieces=None if pieces else max_pieces)
    edges, _ = face_edges(F)
    # With fits every piece is feasible; a forced count is counted here, before anything is built.
    bad = 0 if not pieces else sum(int((~actuate(flat_of(np.flatnonzero(part.labels == p))[0]).feasible).sum())
                                   for p in range(part.n_pieces))

    def piece_flat(idx):
        flat, used = flat_of(idx)
        n = len(V)
        key = {int(a) * n + int(b): e for e, (a, b) in enumerate(edges)}
        g = used[flat.edges]
        of_whole = np.array([key[int(min(a, b)) * n + int(max(a, b))] for a, b in g], dtype=np.int64)
        return flat, of_whole

    def build() -> PiecesResult:
        out = _assemble(surface, options, profile, V, F, edges, part, piece_flat, actuate, cal,
                        alpha=cal.alpha, target=np.linalg.norm(V[edges[:, 1]] - V[edges[:, 0]], axis=1),
                        limits=(W, H))
        for pc, piece_fid in zip(out.pieces, measure.pieces(part.labels, part.n_pieces)):
            pc.fidelity = piece_fid
        out.fidelity, out.length_mm = fid, float(length or 0.0)
        return out

    return Plan(float(length or 0.0), part.n_pieces, bad, fid.max_mm, build)


# -- bending -----------------------------------------------------------------------------------------

def _bending_try(surface, spacing, options, profile, pieces, max_piece, bound):
    from ..design import bending_parameters
    from ..pattern.fidelity import bending_fidelity
    from ..flatten.chebyshev import flatten_bending

    cal = bending_parameters(profile, options)
    whole = flatten_bending(surface, spacing_mm=spacing,
                            curvature_limit_per_mm=profile.material.max_bending_curvature_per_mm)
    fid = bending_fidelity(surface, whole)  # the pieces joined are this net
    if bound is not None and fid.max_mm > bound:
        return None
    F = np.asarray(whole.faces, dtype=np.int64)
    V3 = np.asarray(whole.vertices_3d, dtype=float)
    W, H = _limits(profile, max_piece)
    margin = _fit_margin(options, profile)
    if len(F) == 0:
        raise UserError(f"{surface.source or 'surface'}: the net has no whole cells to cut along; "
                        "try a smaller --net-spacing")
    loose = loose_edges(whole.edges, F)

    def fits(idx):
        return fits_rectangle(whole.vertices[reach_vertices(np.unique(F[idx]), loose)], W, H, margin)

    part = partition(V3, F, pieces=pieces, fits=None if pieces else fits)
    owner = edge_pieces(len(whole.vertices), F, part.labels, whole.edges, part.n_pieces)

    def piece_flat(idx):
        p = int(part.labels[idx[0]])
        of_whole = np.flatnonzero(owner[:, p])
        used = np.unique(np.r_[whole.edges[of_whole].ravel(), F[idx].ravel()])
        remap = -np.ones(len(whole.vertices), dtype=np.int64)
        remap[used] = np.arange(len(used))
        flat = replace(whole, vertices=whole.vertices[used], edges=remap[whole.edges[of_whole]],
                       target_length_mm=whole.target_length_mm[of_whole],
                       bend_angle_rad=whole.bend_angle_rad[of_whole], vertices_3d=V3[used],
                       faces=remap[F[idx]], info=whole.info)
        return flat, of_whole

    def actuate(flat):
        from ..pattern.actuate import actuate_bending

        pattern = actuate_bending(flat, curve=list(cal.points), layer_height_mm=cal.layer_height_mm,
                                  beam_width_mm=options.beam_width_mm, beam_height_mm=options.beam_height_mm,
                                  profile=profile)
        pattern.params.update(source=cal.source, calibrated=cal.calibrated)
        return pattern

    out = _assemble(surface, options, profile, V3, F, whole.edges, part, piece_flat, actuate, cal,
                    alpha=None, target=np.asarray(whole.target_length_mm, float), owner=owner, limits=(W, H))
    from .fidelity import bending_pieces

    _, piece_fids = bending_pieces(surface, whole, [np.flatnonzero(owner[:, p]) for p in range(part.n_pieces)])
    for pc, piece_fid in zip(out.pieces, piece_fids):
        pc.fidelity = piece_fid
    out.fidelity, out.length_mm = fid, float(spacing)
    bad = sum(int((~p.result.pattern.feasible).sum()) for p in out.pieces)
    return Plan(float(spacing), part.n_pieces, bad, fid.max_mm, lambda: out)


# -- both methods --------------------------------------------------------------------------------------

def _assemble(surface, options, profile, V, F, edges, part, piece_flat, actuate, cal, *, alpha, target,
              owner=None, limits=None) -> PiecesResult:
    from ..design import DesignResult, design_title, predict_morph
    from .joins import halve_cut_beams, length_after_mm
    from .labels import add_labels

    if owner is None:
        owner = edge_pieces(len(V), F, part.labels, edges, part.n_pieces)
    cut_whole = owner.sum(axis=1) == 2
    labels_whole = _number_cuts(V, edges, cut_whole, owner)
    title = design_title(options, surface)
    pieces: list[Piece] = []
    timings: dict[str, float] = {}
    for p in range(part.n_pieces):
        t0 = time.perf_counter()
        idx = np.flatnonzero(part.labels == p)
        flat, of_whole = piece_flat(idx)
        flat, turn, box = _turn_for_bed(flat, options, profile, limits)
        cut = cut_whole[of_whole]
        pattern = halve_cut_beams(actuate(flat), cut, profile)
        labels = {int(e): int(labels_whole[of_whole[e]]) for e in np.flatnonzero(cut)}
        pattern, label_fits = add_labels(pattern, labels, profile, box=box)
        name = f"piece-{p + 1}"
        info = {"surface": {"vertices": int(len(flat.vertices)), "faces": int(len(idx))},
                "turned_on_bed_rad": turn, "piece": {"name": name, "of": part.n_pieces}}
        if flat.method == "shrinkage":
            info["flatten"] = flat.info.as_report()
        toolpaths, lines, est = back_end(pattern, profile, f"{title} {name}", info)
        res = DesignResult(options=options, profile=profile, title=f"{title} {name}",
                           surface_source=surface.source, flat=flat, pattern=pattern, toolpaths=toolpaths,
                           gcode=lines, estimate=est, calibration=cal, timings={}, stage_info=info)
        if options.simulate:  # every design says where its shape lands; a piece is a design of its own
            res.simulation = predict_morph(pattern, profile, info)
        missing = [labels[e] for e, ok in label_fits.items() if not ok]
        if missing:
            res.notes.append(f"join label(s) {', '.join(map(str, sorted(missing)))} did not fit on their half "
                             "beams' passive ends: match those halves by assembly.svg")
        pieces.append(Piece(name, idx, of_whole, cut, res, labels, label_fits, bed=p + 1))
        timings[name] = time.perf_counter() - t0
    joins = []
    where: dict[int, list[tuple[int, int]]] = {}
    for i, pc in enumerate(pieces):
        for e_local, label in pc.labels.items():
            where.setdefault(label, []).append((i, e_local))
    for label in sorted(where):
        (ia, ea), (ib, eb) = where[label]
        half = pieces[ia].result.pattern.beam_width_mm / 2
        after = tuple(length_after_mm(pieces[i].result.pattern, e, alpha, half) for i, e in ((ia, ea), (ib, eb)))
        joins.append(Join(label, (ia, ea), (ib, eb), after, float(target[pieces[ia].edge_of_whole[ea]])))
    t0 = time.perf_counter()
    beds = pack_beds(pieces, profile, title, gap_mm=max(2 * options.beam_width_mm, 10.0))
    timings["pack"] = time.perf_counter() - t0
    return PiecesResult(options=options, profile=profile, title=title, surface_source=surface.source,
                        method=options.method, vertices_3d=np.asarray(V, float), faces=F, edges=np.asarray(edges),
                        partition=part, pieces=pieces, joins=joins, timings=timings, beds=beds)


def _turn_for_bed(flat, options, profile, limits):
    """Turn a piece to the rotation split found it fits at (placement.orient_for_bed tries only
    the hull's directions and may miss it); the bed's own orientation when it fits nowhere.
    Returns the turned flat, the turn and the (W, H) box it must keep in its own frame (the bed's
    printable area, or --max-piece), which label tabs may not push it out of."""
    from ..design import orient_for_bed
    from .split import fit_turn, turn_points

    x0, y0, x1, y1 = profile.printable_xy_mm
    W, H = limits if limits is not None else (x1 - x0, y1 - y0)
    if (x1 - x0 >= y1 - y0) != (W >= H):
        W, H = H, W
    angle = fit_turn(flat.vertices, W, H, _fit_margin(options, profile))
    if angle is None:
        return (*orient_for_bed(flat, profile, options.beam_width_mm), (W, H))
    return replace(flat, vertices=turn_points(flat.vertices, angle)), angle, (W, H)


def _number_cuts(V, edges, cut, owner) -> np.ndarray:
    """Join labels 1..J: per pair of pieces, in order along the cut (its principal direction)."""
    labels = np.zeros(len(edges), dtype=np.int64)
    idx = np.flatnonzero(cut)
    if not len(idx):
        return labels
    pair = [tuple(np.flatnonzero(owner[e])) for e in idx]

    order = []
    for pr in sorted(set(pair)):
        sel = idx[[q == pr for q in pair]]
        m = V[edges[sel]].mean(axis=1)
        c = m - m.mean(axis=0)
        axis = np.linalg.svd(c, full_matrices=False)[2][0] if len(sel) > 1 else np.zeros(m.shape[1])
        order.extend(sel[np.argsort(c @ axis, kind="stable")])
    labels[np.asarray(order)] = np.arange(1, len(order) + 1)
    return labels


def bookkeeping(result: PiecesResult) -> dict:
    """Each whole-mesh edge: how many pieces print it, and whether two halves share a label."""
    m = len(result.edges)
    count = np.zeros(m, dtype=np.int64)
    label_of: dict[int, set] = {}
    for pc in result.pieces:
        np.add.at(count, pc.edge_of_whole, 1)
        for e_local, lab in pc.labels.items():
            label_of.setdefault(int(pc.edge_of_whole[e_local]), set()).add(lab)
    halves = np.flatnonzero(count == 2)
    return {"edges": m, "whole": int((count == 1).sum()), "halves": int(len(halves)),
            "missing": int((count == 0).sum()), "more": int((count > 2).sum()),
            "halves_labelled_alike": all(len(label_of.get(int(e), ())) == 1 for e in halves),
            "cut_length_mm": round(result.partition.cut_length_mm, 2)}
