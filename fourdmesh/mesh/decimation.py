"""Decimation to the beam density: quadric edge collapse keeping one disk and its outline."""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass

import numpy as np

from fourdmesh.errors import SurfaceError
from fourdmesh.mesh.outline import fit_outline, min_angle_rad
from fourdmesh.mesh.surface import Surface
from fourdmesh.mesh.topology import Topology, check_open_disk

# Shortest edge that still prints as a beam with a joint at each end and room for an
# actuator between them: about 3.5 beam widths of the default 7.3 mm beam.
MIN_PRINTABLE_EDGE_MM = 25.0


def default_edge_length_mm(surface: Surface) -> float:
    """A beam length that prints: about a twelfth of the part's diagonal, never below the minimum.

    For the 300 x 150 mm lampshade this is about 28 mm (the paper's parts have edges of a few
    centimetres); small parts get MIN_PRINTABLE_EDGE_MM rather than unprintable beams.
    """
    diag = float(np.linalg.norm(surface.vertices.max(axis=0) - surface.vertices.min(axis=0)))
    return max(MIN_PRINTABLE_EDGE_MM, diag / 12.0)


def surface_area_mm2(surface: Surface) -> float:
    v, f = surface.vertices, surface.faces
    return 0.5 * float(np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1).sum())


@dataclass(frozen=True)
class MeshQuality:
    """Edge lengths (mm) and the smallest triangle angle (degrees) of a mesh."""

    edges: int
    mean_edge_length_mm: float
    min_edge_length_mm: float
    max_edge_length_mm: float
    min_angle_deg: float


@dataclass(frozen=True)
class DecimationStats:
    """What :func:`decimate` did. The four fields after ``collapsed`` are set only when it collapsed
    edges (the target was below the input's face count)."""

    faces_before: int
    target_faces: int
    edge_length_target_mm: float | None  # None when a face count set the target
    faces_after: int
    vertices_after: int
    quality: MeshQuality  # of the decimated mesh
    outline_deviation_mm: float  # farthest the new outline strays from the input's
    collapsed: bool = False
    intermediate_faces: int | None = None  # after the fast first pass (None: no fast pass)
    remeshed: bool | None = None  # the isotropic tidy pass kept (False: it would have broken the disk)
    short_edges_collapsed: int | None = None
    final_tries: int | None = None  # final QECD results (one more collapse each) tidied, the best kept
    outline_fitted: int | None = None  # outline vertices slid along the input's outline (dense inputs)

    def as_report(self) -> dict:
        """The report's ``decimate`` section, key for key as the dict this replaced."""
        out = {"faces_before": self.faces_before, "target_faces": self.target_faces,
               "edge_length_target_mm": self.edge_length_target_mm}
        if self.collapsed:
            out.update(intermediate_faces=self.intermediate_faces, remeshed=self.remeshed,
                       short_edges_collapsed=self.short_edges_collapsed, final_tries=self.final_tries)
        return {**out, "faces_after": self.faces_after, "vertices_after": self.vertices_after,
                **asdict(self.quality), "outline_deviation_mm": self.outline_deviation_mm}


def mesh_quality(surface: Surface) -> MeshQuality:
    """Edge lengths and the smallest triangle angle: what the beams and the flattening will see."""
    v, f = surface.vertices, surface.faces
    e = Topology(f, len(v)).edges
    lengths = np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1)
    tri = v[f]
    angles = []
    for k in range(3):
        a = tri[:, (k + 1) % 3] - tri[:, k]
        b = tri[:, (k + 2) % 3] - tri[:, k]
        cos = (a * b).sum(axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return MeshQuality(edges=int(len(e)), mean_edge_length_mm=float(lengths.mean()),
                       min_edge_length_mm=float(lengths.min()), max_edge_length_mm=float(lengths.max()),
                       min_angle_deg=float(np.min(angles)))


def decimate(surface: Surface, *, edge_length_mm: float | None = None, faces: int | None = None,
             prepared: DecimationInput | None = None) -> tuple[Surface, DecimationStats]:
    """Quadric edge collapse (pymeshlab) down to the beam density, keeping one disk and its outline.

    ``faces`` wins over ``edge_length_mm``; with neither, :func:`default_edge_length_mm`.
    A mesh already at or below the target is returned unchanged (nothing is refined).
    ``prepared`` (from :func:`prepare_decimation` on this same surface) carries the work that does
    not depend on the target from one call to the next; without it every call starts afresh.
    """
    entry = prepare_decimation(surface) if prepared is None else prepared
    if entry.surface is not surface:
        raise ValueError("decimate: `prepared` was made for another surface")
    where = surface.source or "surface"
    target = target_faces(surface, edge_length_mm, faces, entry.area_mm2)
    length = None if faces is not None else \
        float(edge_length_mm if edge_length_mm is not None else default_edge_length_mm(surface))
    collapse = {}  # DecimationStats' fields of the collapse, when there is one
    if target >= len(surface.faces):
        _confirm(entry)
        out = surface
    else:
        start, collapse["intermediate_faces"] = _intermediate(surface, entry, target)
        tries, failure = _final_tries(start, target, entry.area_mm2, surface.source)
        if not tries:
            raise SurfaceError(f"{where}: decimating to {target} faces broke the surface "
                               f"({str(failure).split(': ', 1)[-1].split(';')[0]}); ask for more faces "
                               "(--faces) or a shorter --edge-length") from None
        _, out, collapse["remeshed"], collapse["short_edges_collapsed"] = max(tries, key=lambda t: t[0])
        collapse.update(collapsed=True, final_tries=len(tries))
        if collapse["intermediate_faces"] is not None:
            out, collapse["outline_fitted"] = fit_outline(out, entry.outline[:, 0])
    return out, DecimationStats(
        faces_before=int(len(surface.faces)), target_faces=target, edge_length_target_mm=length,
        faces_after=int(len(out.faces)), vertices_after=int(len(out.vertices)), quality=mesh_quality(out),
        outline_deviation_mm=_polyline_deviation(entry.outline, _boundary_polyline(out)), **collapse)


_GOOD_ANGLE = 30.0  # degrees; the paper's meshes and QECD's good runs reach it


def _final_tries(start: Surface, target: int, area_mm2: float, source: str):
    """The final collapses to about ``target`` faces: ([(smallest angle, mesh, remeshed, short edges
    collapsed)], the first SurfaceError met or None).

    QECD's result shifts with the exact face count it stops at: a sliver at one count is often
    gone one collapse later, once the tidy pass has run over it. So when the first result's
    smallest angle is below _GOOD_ANGLE, the same collapse goes on, one edge at a time, and each
    of _FINAL_TRIES results is tidied on its own copy; the best is kept. Going on from the
    first result, rather than collapsing the intermediate afresh to each neighbouring count,
    costs a millisecond a try instead of the whole collapse again (0.05 s from 4000 faces).
    """
    import pymeshlab

    length = float(np.sqrt(area_mm2 / (np.sqrt(3) / 4 * target)))
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=start.vertices, face_matrix=start.faces.astype(np.int32)))
    _collapse(ms, target)
    tries, failure = [], None
    for k in range(_FINAL_TRIES):
        if k:
            if tries and tries[0][0] >= _GOOD_ANGLE:
                break
            faces = ms.current_mesh().face_number()
            if faces <= 2:
                break
            _collapse(ms, faces - 1)  # one more edge (one face on the outline, two inside)
            if ms.current_mesh().face_number() >= faces:
                break  # nothing left that QECD may collapse
        v, f, remeshed = _tidied(ms, length)
        v, f, collapsed = _collapse_short_edges(v, f, _SHORT_EDGE * length)
        out = Surface(v, f, source)
        try:
            check_open_disk(out)
        except SurfaceError as exc:
            failure = failure or exc
            continue
        tries.append((np.degrees(min_angle_rad(v, f)), out, remeshed, collapsed))
    return tries, failure


_FINAL_TRIES = 3


# `design` decimates the same input several times (it tries longer beams until the actuators
# fit). What does not depend on the target is kept, by the caller, in a DecimationInput for
# the next call on the same input: that it passed the disk check, its area and outline, and an
# intermediate mesh. A dense input is first collapsed to about _MID_FACTOR times the target
# (never below _MID_MIN_FACES faces): almost all of QECD's time on a 100k-face mesh goes into
# those first collapses, and the final collapse from the intermediate gives the same outline
# and triangle quality as a direct one (measured on the 100k-face leaf and cap).
# A much denser input first goes through a faster collapse (:func:`_fast_collapse`) down to
# _FAST_FACTOR times the intermediate: QECD's cost is in its first collapses. At 1 the fast
# collapse makes the intermediate itself (QECD only tidies it): 0.05-0.2 s less on the 100k-face
# inputs of tests/bench/test_bench_design.py, whose smallest angles stay within 5 degrees of
# QECD's own and outlines within 1.5x (with the outline fit, 0.7-1.9 mm at 25-28 mm edges).
_MID_FACTOR = 10
_MID_MIN_FACES = 4000
_FAST_FACTOR = 1


@dataclass
class DecimationInput:
    """One input, checked to be one disk, with what every decimation of it needs whatever the target."""

    surface: Surface
    area_mm2: float
    outline: np.ndarray  # (k, 2, 3) boundary segments, to measure each result's outline against
    mid: Surface | None = None  # the intermediate mesh of the last call that needed one
    loop: np.ndarray | None = None  # the outline's vertex indices, in order (the fast collapse fences it)
    checked: bool = True  # False: check_open_disk has yet to pass (the first decimate runs it)


def prepare_decimation(surface: Surface) -> DecimationInput:
    """Measure ``surface`` once for several :func:`decimate` calls on it, and check that it is one
    disk: here, or -- for a dense input that looks like one -- in the first :func:`decimate`,
    on the other core beside its fast collapse. Either way no decimation of a surface that is not
    one disk is returned, and the refusal is :func:`check_open_disk`'s own line."""
    loop = _plain_disk_outline(surface) if len(surface.faces) > _CHECK_BESIDE_FACES else None
    checked = loop is None
    if checked:
        loop = check_open_disk(surface).boundary_loops()[0]
    return DecimationInput(surface, surface_area_mm2(surface), _loop_segments(surface.vertices, loop), loop=loop,
                           checked=checked)


# From this many faces the open-disk check (0.08 s at 100k) runs beside the fast collapse.
_CHECK_BESIDE_FACES = 20_000


def _plain_disk_outline(surface: Surface) -> np.ndarray | None:
    """The outline loop of a surface that passes the cheap parts of the open-disk check --
    finite, every edge in one or two triangles, consistently oriented, and one boundary loop
    through vertices of two boundary edges each -- else None (then the whole check runs first)."""
    v, f = surface.vertices, surface.faces
    if not len(f) or not np.isfinite(v).all() or f.min() < 0 or f.max() >= len(v):
        return None
    topo = Topology(f, len(v))
    be = topo.boundary_edges
    if topo.non_manifold_edges or not topo.consistent or not len(be):
        return None
    if (np.bincount(be.ravel(), minlength=len(v))[np.unique(be)] != 2).any():
        return None
    loops = topo.boundary_loops()
    return loops[0] if len(loops) == 1 and len(loops[0]) == len(be) else None


def _checked(surface: Surface) -> None:
    check_open_disk(surface)  # its Topology stays in the child: only the verdict comes back


def _confirm(entry: DecimationInput, check=None) -> None:
    """Raise check_open_disk's refusal of the input, if it has one (``check``: that check, running)."""
    if not entry.checked:
        check.result() if check is not None else check_open_disk(entry.surface)
        entry.checked = True


def _intermediate(surface: Surface, entry: DecimationInput, target: int) -> tuple[Surface, int | None]:
    """The mesh the final collapse starts from (and its face count, None: the input itself), the
    input checked to be one disk before it is returned."""
    from fourdmesh.overlap import Background

    need = max(_MID_FACTOR * target, _MID_MIN_FACES)
    if len(surface.faces) <= 3 * need:
        _confirm(entry)
        return surface, None
    mid = entry.mid
    if mid is None or not 0.9 * need <= len(mid.faces) <= 3 * need:  # QECD lands near, not on, its target
        v, f = surface.vertices, surface.faces
        if len(f) > 2 * _FAST_FACTOR * need:
            # The fast collapse takes any triangles; the outline it fences passed the cheap checks.
            with Background(_checked, surface) if not entry.checked else contextlib.nullcontext() as check:
                try:
                    v, f = _fast_collapse_disk(surface, _FAST_FACTOR * need, entry.loop)
                except Exception:
                    _confirm(entry, check)  # the check's refusal, if it has one, says more than this
                    raise
                _confirm(entry, check)
        _confirm(entry)
        mid = Surface(*_qecd(v, f, need, preserve_normal=False))
        entry.mid = mid
    return mid, int(len(mid.faces))


# Where the fast collapse to the intermediate count pinches the disk (a scanned face's ragged
# outline: two vertices left where two fans meet), it is collapsed less, to this many times the
# count (0.23 s) -- which kept the face one disk -- rather than QECD collapsing all of it (2.4 s).
_FAST_RETRY = 3


def _fast_collapse_disk(surface: Surface, target: int, loop: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_fast_collapse` to ``target`` faces, else to _FAST_RETRY times as many, else the input."""
    v, f = _fast_collapse(surface, target, loop)
    if len(f) == len(surface.faces) and len(surface.faces) > 2 * _FAST_RETRY * target:
        v, f = _fast_collapse(surface, _FAST_RETRY * target, loop)
    return v, f


def _fast_collapse(surface: Surface, target: int, loop: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Collapse a dense disk to about ``target`` faces with fast-simplification, outline kept.

    fast-simplification (a quadric collapse without boundary weights) lets the outline slide
    and cuts its corners: measured 1.5-2.4 mm on the 100k-face leaf, saddle and plate. So the
    outline is fenced first: a skirt of triangles stands on it, along the surface normal.
    Outline vertices become interior ones whose quadrics hold them in the skirt's planes (a
    corner: in two), and the skirt's free top edge is a border, which that collapse never
    joins to interior vertices; the skirt is cut off again afterwards. If the result is not
    one disk, the input is returned unchanged (QECD then does all the work, only slower).
    """
    import fast_simplification
    import igl

    v, f = surface.vertices, surface.faces
    if loop is None:  # one disk: one loop, running as its faces do
        loop = Topology(f, len(v)).boundary_loops()[0]
    step = float(np.linalg.norm(v[np.roll(loop, -1)] - v[loop], axis=1).mean())
    normals = np.nan_to_num(igl.per_vertex_normals(v, f)[loop])
    top = v[loop] + 4.0 * step * normals
    a, b = loop, np.roll(loop, -1)
    at = len(v) + np.arange(len(loop))
    bt = np.roll(at, -1)
    skirt = np.concatenate([np.column_stack([b, a, at]), np.column_stack([b, at, bt])])
    vs, fs = np.vstack([v, top]), np.vstack([f, skirt]).astype(np.int32)
    keep = target + len(skirt)
    vo, fo = fast_simplification.simplify(vs, fs, target_reduction=1.0 - keep / len(fs), agg=7)
    on_border = np.zeros(len(vo), dtype=bool)
    on_border[Topology(fo, len(vo)).boundary_edges.ravel()] = True
    fo = fo[~on_border[fo].any(axis=1)]
    used = np.flatnonzero(np.bincount(fo.ravel(), minlength=len(vo)))
    remap = np.full(len(vo), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    out_v, out_f = np.asarray(vo[used], dtype=np.float64), remap[fo]
    try:
        check_open_disk(Surface(out_v, out_f))
    except SurfaceError:
        return v, f
    return out_v, out_f


def target_faces(surface: Surface, edge_length_mm, faces, area_mm2: float | None = None) -> int:
    """The face count a decimation aims at: ``faces``, or the count of equilateral triangles of side
    ``edge_length_mm`` (default :func:`default_edge_length_mm`) that cover the surface."""
    where = surface.source or "surface"
    if faces is not None:
        if int(faces) < 2:
            raise SurfaceError(f"{where}: --faces must be at least 2 (got {faces})")
        return int(faces)
    length = default_edge_length_mm(surface) if edge_length_mm is None else float(edge_length_mm)
    if not np.isfinite(length) or length <= 0:
        raise SurfaceError(f"{where}: --edge-length must be a positive number of mm (got {edge_length_mm})")
    # Equilateral triangles of side l cover sqrt(3)/4 l^2 each.
    area = surface_area_mm2(surface) if area_mm2 is None else area_mm2
    return max(2, int(round(area / (np.sqrt(3) / 4 * length**2))))


# Boundary weight: how much more the outline's quadrics count than the interior's. Large
# enough that the outline is kept within a fraction of an edge, small enough that boundary
# vertices still collapse along it (preserveboundary=True would freeze them all: slivers).
_BOUNDARY_WEIGHT = 30.0
_RELAX_ITERATIONS = 8


def _qecd(v: np.ndarray, f: np.ndarray, target: int, *, preserve_normal: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """QECD of (v, f) to ``target`` faces.

    ``preserve_normal=False`` is for the intermediate pass only: at ten times the final
    density no face turned by more than 60 degrees without the normal test (leaf, cap and
    saddle of 80k-150k faces), and skipping it saves a third of that pass; the final
    collapse keeps it on.
    """
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v, face_matrix=f.astype(np.int32)))
    _collapse(ms, target, preserve_normal=preserve_normal)
    return _arrays(ms.current_mesh())


def _collapse(ms, target: int, *, preserve_normal: bool = True) -> None:
    """QECD of the MeshSet's current mesh to ``target`` faces, in place."""
    ms.meshing_decimation_quadric_edge_collapse(
        targetfacenum=int(target), qualitythr=0.6, preserveboundary=False, boundaryweight=_BOUNDARY_WEIGHT,
        preservenormal=preserve_normal, preservetopology=True, optimalplacement=True, planarquadric=True,
        planarweight=0.002, qualityweight=False, autoclean=True)


def _arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertex_matrix(), dtype=np.float64), np.asarray(mesh.face_matrix(), dtype=np.int64)


def _tidied(ms, length: float) -> tuple[np.ndarray, np.ndarray, bool]:
    """The current mesh after isotropic remeshing passes, done on a copy (the current mesh is
    left as it was), and whether they were kept (False: the plain QECD result)."""
    import pymeshlab

    plain, collapsed = _arrays(ms.current_mesh()), ms.current_mesh_id()
    ms.generate_copy_of_current_mesh()
    # QECD leaves some short edges and thin triangles (unprintable beams); a few isotropic
    # remeshing passes at the same density even them out, projected back onto the input and
    # kept within a tenth of an edge of it. Boundary corners sharper than 60 degrees stay.
    ms.meshing_isotropic_explicit_remeshing(
        iterations=_RELAX_ITERATIONS, adaptive=False, targetlen=pymeshlab.PureValue(length),
        featuredeg=60.0, checksurfdist=True, maxsurfdist=pymeshlab.PureValue(0.1 * length), reprojectflag=True)
    relaxed = _arrays(ms.current_mesh())
    ms.set_current_mesh(collapsed)
    try:
        check_open_disk(Surface(*relaxed))
    except SurfaceError:
        return (*plain, False)  # the tidy pass must never cost the disk: keep the plain QECD result
    return (*relaxed, True)


def _boundary_polyline(surface: Surface) -> np.ndarray:
    """(k, 2, 3) segments of the boundary (one disk: one loop)."""
    return _loop_segments(surface.vertices, Topology(surface.faces, len(surface.vertices)).boundary_loops()[0])


def _loop_segments(vertices: np.ndarray, loop: np.ndarray) -> np.ndarray:
    p = vertices[loop]
    return np.stack([p, np.roll(p, -1, axis=0)], axis=1)


def _points_to_segments(points: np.ndarray, segs: np.ndarray, chunk: int = 2048) -> np.ndarray:
    a, ab = segs[:, 0], segs[:, 1] - segs[:, 0]
    denom = np.maximum((ab * ab).sum(axis=1), 1e-300)
    out = np.empty(len(points))
    for s in range(0, len(points), chunk):
        p = points[s:s + chunk, None, :]
        t = np.clip(((p - a) * ab).sum(axis=2) / denom, 0.0, 1.0)
        d = p - (a + t[..., None] * ab)
        out[s:s + chunk] = np.sqrt((d * d).sum(axis=2)).min(axis=1)
    return out


def outline_deviation_mm(original: Surface, decimated: Surface, prepared: DecimationInput | None = None) -> float:
    """Symmetric Hausdorff distance between the two boundary polylines (vertices and midpoints).
    ``prepared``: :func:`prepare_decimation` of ``original``, whose outline it already holds."""
    if prepared is not None and prepared.surface is not original:
        raise ValueError("outline_deviation_mm: `prepared` was made for another surface")
    outline = prepared.outline if prepared is not None else _boundary_polyline(original)
    return _polyline_deviation(outline, _boundary_polyline(decimated))


def _polyline_deviation(s0: np.ndarray, s1: np.ndarray) -> float:
    p0 = np.vstack([s0[:, 0], s0.mean(axis=1)])
    p1 = np.vstack([s1[:, 0], s1.mean(axis=1)])
    return float(max(_points_to_segments(p0, s1).max(), _points_to_segments(p1, s0).max()))


# An edge shorter than this fraction of the target length is a beam too short to print well
# and, next to it, a thin triangle: QECD keeps one now and then where the outline turns
# sharply (a vertex left 2 mm from a leaf's tip, say), and the remeshing pass keeps it as a
# feature. Collapsing it where that makes the worst nearby angle better fixes those few.
_SHORT_EDGE = 0.3


def _collapse_short_edges(v: np.ndarray, f: np.ndarray, min_len: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Collapse edges shorter than ``min_len`` one at a time, each only if it improves the mesh.

    A collapse is kept when it is a legal edge collapse (the link condition; never two
    outline vertices joined across the inside), turns no triangle over, and raises the
    smallest angle of the triangles around it. A boundary vertex stays where it is; of two,
    the sharper corner. Meshes here have a few hundred faces, so plain loops are fine.

    An edge refused stays refused until a collapse changes what its test reads -- the faces,
    rings and positions around its two ends, all within the kept vertex's ring -- so each pass
    tries only the others (the same collapses, in the same order: a scanned face's ragged mesh
    had thousands of short edges refused again after every collapse, 0.5-2.4 s a decimation).
    """
    v0, f0 = v, f
    v, f, done = v.copy(), f.copy(), 0
    refused: set[tuple[int, int]] = set()
    while True:
        topo = Topology(f, len(v))
        e = topo.edges
        lengths = np.linalg.norm(v[e[:, 1]] - v[e[:, 0]], axis=1)
        on_boundary = np.zeros(len(v), dtype=bool)
        on_boundary[topo.boundary_edges.ravel()] = True
        step = None
        for k in np.argsort(lengths):  # shortest first; one collapse, then the topology anew
            if lengths[k] >= min_len:
                break
            pair = (int(e[k, 0]), int(e[k, 1]))
            if pair in refused:
                continue
            step = _try_collapse(v, f, *pair, on_boundary, topo.edge_face_count[k] == 1)
            if step is not None:
                break
            refused.add(pair)
        if step is None:
            break
        v, f, kept = step
        touched = set(f[(f == kept).any(axis=1)].ravel().tolist()) | {kept}
        refused = {pair for pair in refused if pair[0] not in touched and pair[1] not in touched}
        done += 1
    if not done:
        return v0, f0, 0
    used = np.flatnonzero(np.bincount(f.ravel(), minlength=len(v)))
    remap = np.full(len(v), -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    v, f = v[used], remap[f]
    try:
        check_open_disk(Surface(v, f))
    except SurfaceError:
        return v0, f0, 0
    return v, f, done


def _try_collapse(v, f, a, b, on_boundary, boundary_edge: bool):
    if on_boundary[a] and on_boundary[b] and not boundary_edge:
        return None  # would pinch the disk into two
    if on_boundary[b] and not on_boundary[a] or (on_boundary[a] and on_boundary[b]
                                                   and _corner_angle(v, f, b) < _corner_angle(v, f, a)):
        a, b = b, a  # keep a: the boundary vertex, or the sharper of two corners
    around = np.flatnonzero((f == a).any(axis=1) | (f == b).any(axis=1))
    shared = around[(f[around] == a).any(axis=1) & (f[around] == b).any(axis=1)]
    if len(shared) != (1 if boundary_edge else 2):
        return None
    ring = lambda x: set(f[(f == x).any(axis=1)].ravel().tolist()) - {x}  # noqa: E731
    opposite = set(f[shared].ravel().tolist()) - {a, b}
    if (ring(a) & ring(b)) != opposite:
        return None  # the link condition: the collapse would fold or pinch the surface
    position = v[a] if on_boundary[a] else 0.5 * (v[a] + v[b])
    keep = np.setdiff1d(around, shared)
    new_faces = np.where(f[keep] == b, a, f[keep])
    new_v = v.copy()
    new_v[a] = position
    before_n, after_n = _normals(v, f[keep]), _normals(new_v, new_faces)
    if not np.isfinite(after_n).all() or ((before_n * after_n).sum(axis=1) < 0.2).any():
        return None
    if min_angle_rad(new_v, new_faces) <= min_angle_rad(v, f[around]):
        return None
    out = f.copy()
    out[keep] = new_faces
    return new_v, np.delete(out, shared, axis=0), a


def _normals(v, f):
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    with np.errstate(invalid="ignore", divide="ignore"):
        return n / np.linalg.norm(n, axis=1)[:, None]


def _corner_angle(v, f, x) -> float:
    """Sum of the angles at boundary vertex ``x`` in its triangles: small at a sharp corner."""
    total = 0.0
    for face in f[(f == x).any(axis=1)]:
        k = int(np.flatnonzero(face == x)[0])
        p, q = v[face[(k + 1) % 3]] - v[x], v[face[(k + 2) % 3]] - v[x]
        total += float(np.arccos(np.clip(p @ q / max(np.linalg.norm(p) * np.linalg.norm(q), 1e-300), -1, 1)))
    return total
