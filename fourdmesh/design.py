"""The ``design`` pipeline: a surface in, a printable pattern and its report out.

::

    surface -> (shrinkage) decimate -> flatten_shrinkage ----\\
            -> (bending)  flatten_bending (Chebyshev net) ---+-> actuate -> plan_toolpaths
            -> place_on_bed -> build_gcode (G-code lines + their estimate)

:func:`run_design` strings the stages together and times each one; it does not write
anything. :func:`write_outputs` writes every output into a staging folder beside OUTDIR and
then moves each file into place, so a failure leaves OUTDIR as it was.

Without ``--edge-length`` or ``--faces`` the shrinkage method starts from the surface's
default beam length and lengthens it (see ``AUTO_EDGE_FACTORS``) until every actuator fits
between its joints; the report lists the tries.

An infeasible pattern (an edge whose actuator does not fit) is still designed to the end:
the report and the preview show what is wrong. Its G-code is written only when the user
allows infeasible edges (``DesignOptions.allow_infeasible``); otherwise OUTDIR gets the
report, ``pattern.json`` and ``preview.svg``, and no ``pattern.gcode`` (a stale one from an
earlier run is removed, so the folder never pairs a report with G-code it does not describe).
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import defaults
from .errors import UserError
from .pattern import FlatMesh, Pattern, Toolpaths
from .placement import bed_extent as _bead_extent, orient_for_bed, refuse_oversize  # noqa: F401 - design's names

METHODS = ("shrinkage", "bending")

Progress = Callable[[str, int, int], None]  # (stage name, stage index, number of stages)


@dataclass(frozen=True)
class DesignOptions:
    method: str = "shrinkage"
    edge_length_mm: float | None = None  # shrinkage: decimation target (or faces)
    faces: int | None = None
    net_spacing_mm: float | None = None  # bending: Chebyshev net spacing
    beam_width_mm: float = defaults.BEAM_WIDTH_MM
    beam_height_mm: float = defaults.BEAM_HEIGHT_MM
    units: str = "mm"
    allow_infeasible: bool = False
    calibration: str | os.PathLike | None = None
    material: str | None = None
    allow_extrapolation: bool = False
    title: str | None = None

    def check(self, profile) -> None:
        """Refuse options no stage could use, before any work is done."""
        if self.method not in METHODS:
            raise UserError(f"unknown method {self.method!r}; use one of: {', '.join(METHODS)}")
        if self.edge_length_mm is not None and self.faces is not None:
            raise UserError("give --edge-length or --faces, not both")
        if self.method == "shrinkage" and self.net_spacing_mm is not None:
            raise UserError("--net-spacing sets the bending method's net; for --method shrinkage use --edge-length")
        if self.method == "bending" and (self.edge_length_mm is not None or self.faces is not None):
            raise UserError("--edge-length / --faces set the shrinkage method's mesh; "
                            "for --method bending use --net-spacing")
        for name in ("edge_length_mm", "net_spacing_mm", "beam_width_mm", "beam_height_mm"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise UserError(f"--{name[:-3].replace('_', '-')} must be a positive number of mm (got {value})")
        if self.faces is not None and self.faces < 2:
            raise UserError(f"--faces must be at least 2 (got {self.faces})")
        if self.beam_width_mm < 2 * profile.process.line_width_mm:
            raise UserError(f"--beam-width {self.beam_width_mm:g} mm is under two line widths "
                            f"({2 * profile.process.line_width_mm:g} mm for {profile.name}); a beam needs at least two")
        if self.beam_height_mm > profile.build_volume.z_mm:
            raise UserError(f"--beam-height {self.beam_height_mm:g} mm is taller than the build volume "
                            f"({profile.build_volume.z_mm:g} mm)")


@dataclass
class DesignResult:
    options: DesignOptions
    profile: object
    title: str
    surface_source: str
    flat: FlatMesh
    pattern: Pattern
    toolpaths: Toolpaths  # on the bed
    gcode: list[str]
    estimate: object  # fourdmesh.estimate.Estimate
    calibration: object  # ShrinkageChoice | BendingCurve
    timings: dict[str, float] = field(default_factory=dict)
    stage_info: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)

    @property
    def feasible(self) -> bool:
        return bool(self.pattern.feasible.all())

    def report(self) -> dict:
        from .report import build_report

        return build_report(self)


# -- surfaces -----------------------------------------------------------------------

def _samples() -> dict[str, Callable]:
    from . import samples

    return {
        "leaf": samples.leaf_lampshade,
        "cap": lambda: samples.spherical_cap(n=40),
        "dome": lambda: samples.dome(n=40),
        "saddle": lambda: samples.saddle(n=40),
        "plane": lambda: samples.plane(n=30),
        "cylinder": lambda: samples.cylinder_patch(n=40),
    }


def resolve_surface(surface_or_path, units: str = "mm"):
    """A Surface, a mesh file path, or ``sample:NAME`` for a built-in sample."""
    from .surface import Surface, load_surface

    if isinstance(surface_or_path, Surface):
        return surface_or_path
    text = str(surface_or_path)
    if text.startswith("sample:"):
        name = text.split(":", 1)[1]
        makers = _samples()
        if name not in makers:
            raise UserError(f"unknown sample {name!r}; built-in samples: {', '.join('sample:' + k for k in makers)}")
        if units != "mm":  # a sample has no file units; scaling it silently would surprise
            raise UserError(f"--units {units} applies to mesh files; built-in samples are in mm (drop --units)")
        return makers[name]()
    return load_surface(text, units=units)


# -- calibration ----------------------------------------------------------------------

def shrinkage_parameters(profile, options: DesignOptions):
    from .calibrate import shrinkage_choice

    return shrinkage_choice(profile, path=options.calibration, material=options.material,
                            allow_extrapolation=options.allow_extrapolation)


def bending_parameters(profile, options: DesignOptions):
    from .calibrate import bending_curve

    return bending_curve(profile, path=options.calibration, material=options.material)


# -- the pipeline -----------------------------------------------------------------------

class _Stages:
    """Runs named stages in order, timing each and reporting progress."""

    def __init__(self, names: list[str], progress: Progress | None):
        self.names, self.progress, self.timings = names, progress, {}

    @contextlib.contextmanager
    def stage(self, name: str):
        if self.progress:
            self.progress(name, self.names.index(name), len(self.names))
        t0 = time.perf_counter()
        yield
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - t0  # retries add up

    def done(self):
        if self.progress:
            self.progress("done", len(self.names), len(self.names))


def stage_names(method: str) -> list[str]:
    # Calibration right after loading: a bad calibration file is refused before the slow stages.
    middle = ["decimate", "flatten"] if method == "shrinkage" else ["chebyshev net"]
    return ["load", "calibration", *middle, "actuate", "toolpaths", "place", "gcode + estimate"]


def run_design(surface_or_path, options: DesignOptions, profile, *, progress: Progress | None = None) -> DesignResult:
    """Design the flat pattern for a surface and its G-code; nothing is written to disk."""
    from .surface import check_open_disk

    options.check(profile)
    st = _Stages(stage_names(options.method), progress)
    info: dict = {}
    with st.stage("load"):
        surface = resolve_surface(surface_or_path, options.units)
        if options.method == "bending":
            check_open_disk(surface)  # decimate() checks it for the shrinkage method
        info["surface"] = {"vertices": int(len(surface.vertices)), "faces": int(len(surface.faces))}
    if options.method == "shrinkage":
        flat, cal, pattern = _shrinkage_front(surface, options, profile, st, info)
    else:
        flat, cal, pattern = _bending_front(surface, options, profile, st, info)
    try:
        refuse_oversize(pattern, profile)
    except UserError as exc:  # fourdmesh.pieces.design splits a design that does not fit
        from .pieces import TooLarge

        raise TooLarge(str(exc)) from None
    toolpaths, lines, est = _back_end(pattern, profile, st, _title(options, surface), info)
    st.done()
    return DesignResult(options=options, profile=profile, title=_title(options, surface),
                        surface_source=surface.source or str(surface_or_path), flat=flat, pattern=pattern,
                        toolpaths=toolpaths, gcode=lines, estimate=est, calibration=cal,
                        timings=st.timings, stage_info=info)


def _title(options: DesignOptions, surface) -> str:
    if options.title:
        return options.title
    from .surface import FORMATS

    # A mesh file is named by its stem ("cap.stl" and "/x/cap.stl" alike); a sample by its description.
    src = Path(surface.source or "")
    name = src.stem if src.suffix.lower().lstrip(".") in FORMATS else surface.source
    return f"{name or 'surface'} ({options.method})"


# Without --edge-length/--faces (shrinkage) or --net-spacing (bending), the default beam
# length is tried first and then longer ones until every actuator fits between its joints
# (joints take a fixed length at each end, so longer beams leave relatively more room for the
# actuator; for the bending net, where the outline cuts the grid also changes with the spacing).
AUTO_EDGE_FACTORS = (1.0, 1.25, 1.5, 1.8, 2.2)


def _search_lengths(lengths, try_one) -> tuple[tuple, list[dict]]:
    """Run ``try_one(length) -> (pattern, *rest)`` for each length until a pattern is feasible.

    Returns the try with the fewest infeasible edges (the first of equals) and a row per try.
    """
    best, tried = None, []
    for length in lengths:
        out = try_one(length)
        bad = int((~out[0].feasible).sum())
        tried.append({"edge_length_mm": length, "edges": int(len(out[0].flat.edges)), "infeasible": bad})
        if best is None or bad < best[0]:
            best = (bad, out)
        if bad == 0:
            break
    return best[1], tried


def _search_note(what: str, tried: list[dict]) -> str:
    return f"default {what} lengthened to fit the actuators: " + "; ".join(
        f"{t['edge_length_mm']:.1f} mm -> {t['infeasible']} infeasible of {t['edges']}" for t in tried)


def _shrinkage_front(surface, options, profile, st, info):
    from .flatten.shrinkage import flatten_shrinkage
    from .surface import decimate, default_edge_length_mm, outline_deviation_mm

    with st.stage("calibration"):
        cal = shrinkage_parameters(profile, options)
    auto = options.edge_length_mm is None and options.faces is None
    base = default_edge_length_mm(surface)
    first: list = []  # the first try's mesh and the input's face count

    def try_one(length):
        with st.stage("decimate"):
            # Longer beams are decimated from the first try's mesh, not the (large) input again.
            mesh, dec = decimate(first[0] if first else surface, edge_length_mm=length, faces=options.faces)
            if not first:
                first.extend((mesh, dec["faces_before"]))
            else:
                dec.update(faces_before=first[1], outline_deviation_mm=outline_deviation_mm(surface, mesh))
        with st.stage("flatten"):
            flat, turn = orient_for_bed(flatten_shrinkage(mesh), profile, options.beam_width_mm)
        with st.stage("actuate"):
            pattern = _actuate_shrinkage(flat, cal, options, profile)
        return pattern, dec, turn

    lengths = [base * f for f in AUTO_EDGE_FACTORS] if auto else [options.edge_length_mm]
    (pattern, info["decimate"], info["turned_on_bed_rad"]), tried = _search_lengths(lengths, try_one)
    flat = pattern.flat
    info["flatten"] = dict(flat.info)
    pattern.notes.extend(flat.info.get("notes", ()))
    if auto:
        info["edge_length_search"] = tried
        if len(tried) > 1:
            pattern.notes.append(_search_note("edge length", tried))
    return flat, cal, pattern


def _actuate_shrinkage(flat, cal, options, profile) -> Pattern:
    from .actuate import actuate_shrinkage

    pattern = actuate_shrinkage(flat, alpha=cal.alpha, layer_height_mm=cal.layer_height_mm,
                                beam_width_mm=options.beam_width_mm, beam_height_mm=options.beam_height_mm,
                                profile=profile)
    pattern.params.update(source=cal.source, calibrated=cal.calibrated)
    pattern.notes.extend(getattr(cal, "warnings", ()))
    return pattern


def _bending_front(surface, options, profile, st, info):
    from .actuate import actuate_bending
    from .flatten.chebyshev import flatten_bending
    from .surface import default_edge_length_mm

    with st.stage("calibration"):
        cal = bending_parameters(profile, options)

    def try_one(spacing):
        with st.stage("chebyshev net"):
            flat = flatten_bending(surface, spacing_mm=spacing,
                                   curvature_limit_per_mm=profile.material.max_bending_curvature_per_mm)
            flat, turn = orient_for_bed(flat, profile, options.beam_width_mm)
        with st.stage("actuate"):
            pattern = actuate_bending(flat, curve=list(cal.points), layer_height_mm=cal.layer_height_mm,
                                      beam_width_mm=options.beam_width_mm, beam_height_mm=options.beam_height_mm,
                                      profile=profile)
        return pattern, spacing, turn

    auto = options.net_spacing_mm is None
    base = default_edge_length_mm(surface)
    spacings = [base * f for f in AUTO_EDGE_FACTORS] if auto else [options.net_spacing_mm]
    (pattern, spacing, info["turned_on_bed_rad"]), tried = _search_lengths(spacings, try_one)
    flat = pattern.flat
    info["chebyshev"] = {"spacing_mm": spacing, **dict(flat.info)}
    pattern.params.update(source=cal.source, calibrated=cal.calibrated)
    pattern.notes.extend(getattr(cal, "warnings", ()))
    pattern.notes.extend(flat.info.get("notes", ()))  # the net's own warnings (curvature, unplaced)
    if auto:
        info["net_spacing_search"] = tried
        if len(tried) > 1:
            pattern.notes.append(_search_note("net spacing", tried))
    return flat, cal, pattern


def _back_end(pattern: Pattern, profile, st: _Stages, title: str, info: dict):
    from .gcode import build_gcode
    from .placement import place_on_bed
    from .toolpath import plan_toolpaths

    with st.stage("toolpaths"):
        local = plan_toolpaths(pattern, profile)
    with st.stage("place"):
        placed = place_on_bed(local, profile)
        # place_on_bed translates: pattern.json's pattern-frame coordinates + offset = bed.
        offset = _first_point(placed) - _first_point(local)
        info["placement"] = {"offset_mm": [round(float(v), 4) for v in offset],
                             "bed_extent_mm": _bead_extent(placed)}
    with st.stage("gcode + estimate"):
        # build_gcode estimates the program for its header and M73 lines (fourdmesh.estimate);
        # that estimate is the design's: estimating the same lines again would only cost time.
        meta = {"method": pattern.flat.method, "edges": int(len(pattern.flat.edges)),
                "infeasible_edges": int((~pattern.feasible).sum())}
        program = build_gcode(placed, profile, title=title, meta=meta)
    return placed, program.lines, program.estimate


def _first_point(toolpaths: Toolpaths) -> np.ndarray:
    for layer in toolpaths.layers:
        for path in layer.paths:
            if len(path.points):
                return path.points[0]
    return np.zeros(2)


# -- outputs ------------------------------------------------------------------------------

def pattern_json(result: DesignResult) -> dict:
    """The flat pattern for other tools (pattern frame, before placement on the bed)."""
    p, flat = result.pattern, result.pattern.flat
    by_edge: dict[int, list] = {}
    at_vertices = []  # joints (valence > 2) and solid corners (valence 2)
    for b in p.blocks:
        entry = {"kind": b.kind.value, "outline": np.round(b.outline, 4).tolist(), "layers": list(b.layers),
                 "raster_angle_rad": round(float(b.raster_angle_rad), 6), "density": b.density}
        if b.edge >= 0:
            by_edge.setdefault(b.edge, []).append(entry)
        else:
            at_vertices.append({"vertex": int(b.vertex), **entry})
    l0 = flat.flat_length_mm
    edges = []
    for e, (a, b) in enumerate(flat.edges):
        row = {"index": e, "vertices": [int(a), int(b)], "l0_mm": round(float(l0[e]), 5),
               "l1_mm": round(float(flat.target_length_mm[e]), 5),
               "actuator_length_mm": round(float(p.actuator_length_mm[e]), 5),
               "required": float(p.required_mm[e]), "available": float(p.available_mm[e]),
               "feasible": bool(p.feasible[e]), "blocks": by_edge.get(e, [])}
        if flat.method == "bending":
            row["bend_angle_rad"] = float(flat.bend_angle_rad[e])
        edges.append(row)
    return {
        "format": 1, "method": flat.method, "units": "mm", "frame": "pattern (flat mesh) coordinates",
        "beam_width_mm": p.beam_width_mm, "beam_height_mm": p.beam_height_mm,
        "layer_height_mm": p.layer_height_mm, "layers": p.n_layers,
        "required_unit": "rad" if flat.method == "bending" else "mm of shrink",
        "bed_offset_mm": result.stage_info.get("placement", {}).get("offset_mm"),
        "params": _plain(p.params),
        "vertices": np.round(flat.vertices, 5).tolist(),
        "vertices_3d": None if flat.vertices_3d is None else np.round(flat.vertices_3d, 5).tolist(),
        "edges": edges, "vertex_blocks": at_vertices,
    }


def _plain(value):
    from .report import _jsonable

    return _jsonable(value)


def check_outdir(outdir) -> None:
    """Refuse an OUTDIR the outputs cannot go to, before the (slow) design runs.

    Tries what :func:`write_outputs` will do -- a staging folder beside OUTDIR, in its
    nearest existing ancestor -- rather than trusting permission bits (root, read-only mounts).
    """
    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise UserError(f"{outdir}: exists and is not a folder; give -o a folder for the outputs")
    base = outdir.absolute().parent
    while not base.exists():
        base = base.parent
    if not base.is_dir():
        raise UserError(f"{outdir}: {base} is not a folder; give -o a folder for the outputs")
    try:
        os.rmdir(tempfile.mkdtemp(prefix=".fourdmesh-check.", dir=base))
    except OSError as exc:
        raise UserError(f"{outdir}: cannot write outputs there ({exc.strerror or exc})") from None


def write_outputs(result: DesignResult, outdir, *, gcode: bool | None = None) -> dict[str, Path]:
    """Write the outputs into OUTDIR; returns name -> path of what was written.

    ``gcode`` defaults to: the pattern is feasible, or infeasible edges are allowed.
    """
    from .preview import svg_text
    from .report import format_report

    outdir = Path(outdir)
    check_outdir(outdir)
    with_gcode = (result.feasible or result.options.allow_infeasible) if gcode is None else gcode
    rep = result.report()
    contents = {
        "pattern.json": json.dumps(pattern_json(result), separators=(",", ":")) + "\n",
        "preview.svg": svg_text(result.pattern, title=result.title),
        "report.txt": format_report(rep),
        "report.json": json.dumps(rep, indent=2) + "\n",
    }
    if with_gcode:
        contents["pattern.gcode"] = "\n".join(result.gcode) + "\n"
    # pieces.json would say OUTDIR holds an earlier design in pieces (fourdmesh print reads it first).
    return _publish(outdir, contents, remove=("pieces.json",) if with_gcode else ("pattern.gcode", "pieces.json"))


def _publish(outdir: Path, contents: dict[str, str], remove=()) -> dict[str, Path]:
    parent = outdir.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.", suffix=".tmp", dir=parent))
    except OSError as exc:
        raise UserError(f"{outdir}: cannot write outputs there ({exc.strerror})") from None
    try:
        for name, text in contents.items():
            with open(stage / name, "w", encoding="utf-8", newline="\n") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
        outdir.mkdir(parents=True, exist_ok=True)
        written = {}
        for name in contents:
            os.replace(stage / name, outdir / name)
            written[name] = outdir / name
        for name in remove:
            with contextlib.suppress(FileNotFoundError):
                (outdir / name).unlink()
        return written
    except OSError as exc:
        raise UserError(f"{outdir}: cannot write outputs ({exc.strerror or exc})") from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)
