"""The ``design`` pipeline: a surface in, a printable pattern and its report out.

::

    surface -> (shrinkage) decimate -> flatten_shrinkage ----\\
            -> (bending)  flatten_bending (Chebyshev net) ---+-> actuate -> plan_toolpaths
            -> place_on_bed -> build_gcode (G-code lines + their estimate)

:func:`run_design` strings the stages together and times each one; it does not write
anything. :func:`write_outputs` (:mod:`fourdmesh.outputs`) writes every output into a staging folder
beside OUTDIR and then moves each file into place, so a failure leaves OUTDIR as it was.

Without ``--edge-length`` or ``--faces`` (``--net-spacing`` for bending) the beam length is
searched (:mod:`fourdmesh.pattern.density`): the finest that is feasible within ``--max-deviation``;
the report lists the tries and which limit decided. When none is both, the design is refused
(:class:`fourdmesh.pattern.density.DesignRefused`, exit 2) with one line saying what would be needed.

An infeasible pattern (an edge whose actuator does not fit) is still designed to the end:
the report and the preview show what is wrong. Its G-code is written only when the user
allows infeasible edges (``DesignOptions.allow_infeasible``); otherwise OUTDIR gets the
report, ``pattern.json`` and ``preview.svg``, and no ``pattern.gcode`` (a stale one from an
earlier run is removed, so the folder never pairs a report with G-code it does not describe).
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from . import defaults
from .errors import UserError
from .outputs import (  # noqa: F401 - the files a design writes: fourdmesh.design's names too
    SIMULATE_PICTURES, check_outdir, pattern_json, publish_outputs, simulation_files, write_outputs,
)
from .pattern.model import FlatMesh, Pattern, Toolpaths
from .overlap import Background
from .fabrication.placement import (  # noqa: F401 - design's names
    bed_extent as _bead_extent, orient_for_bed, refuse_oversize,
)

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
    # Fidelity bound: "2%" of the surface's bounding-box diagonal, or a number of mm; None is the
    # method's default (fourdmesh.pattern.fidelity.DEFAULT_MAX_DEVIATION_PCT: 2 % shrinkage, 15 % bending).
    max_deviation: str | float | None = None
    # Predict the triggered shape (fourdmesh.simulate) and put its deviation in the report.
    simulate: bool = True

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
        if self.max_deviation is not None:
            from .pattern.fidelity import parse_max_deviation

            parse_max_deviation(self.max_deviation)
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
    estimate: object  # fourdmesh.fabrication.estimate.Estimate
    calibration: object  # ShrinkageChoice | BendingCurve
    timings: dict[str, float] = field(default_factory=dict)
    stage_info: dict = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    verdict: object = None  # fourdmesh.pattern.density.DensityVerdict: which limit decided the density
    simulation: object = None  # fourdmesh.simulate.SimulationResult, unless --no-simulate
    # (that simulation, the texts of its files) made beside the other stages; outputs.simulation_files
    # uses them while ``simulation`` is still that object.
    simulation_texts: tuple | None = None

    @property
    def feasible(self) -> bool:
        return bool(self.pattern.feasible.all())

    def report(self) -> dict:
        from .report import build_report

        return build_report(self)


# -- surfaces -----------------------------------------------------------------------

def _samples() -> dict[str, Callable]:
    from .mesh import samples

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
    from .mesh.io import MESH_FORMATS, check_scale, load_surface
    from .mesh.surface import Surface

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
    surface = load_surface(text, units=units)
    mesh_file = Path(text).suffix.lower().lstrip(".") in MESH_FORMATS  # CAD files carry their own units
    check_scale(surface.vertices, surface.source or text, units if mesh_file else None)
    return surface


# -- calibration ----------------------------------------------------------------------

def shrinkage_parameters(profile, options: DesignOptions):
    from .calibration import shrinkage_choice

    return shrinkage_choice(profile, path=options.calibration, material=options.material,
                            allow_extrapolation=options.allow_extrapolation)


def bending_parameters(profile, options: DesignOptions):
    from .calibration import bending_curve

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
    return ["load", "calibration", *middle, "actuate", "fidelity", "toolpaths", "place", "gcode + estimate",
            "simulate"]


def run_design(surface_or_path, options: DesignOptions, profile, *, progress: Progress | None = None) -> DesignResult:
    """Design the flat pattern for a surface and its G-code; nothing is written to disk."""
    from .overlap import design_quiet

    with design_quiet():
        return _run_design(surface_or_path, options, profile, progress)


def _run_design(surface_or_path, options: DesignOptions, profile, progress: Progress | None) -> DesignResult:
    from .mesh.topology import check_open_disk

    options.check(profile)
    st = _Stages(stage_names(options.method), progress)
    info: dict = {}
    with st.stage("load"):
        surface = resolve_surface(surface_or_path, options.units)
        if options.method == "bending":
            check_open_disk(surface)  # decimate() checks it for the shrinkage method
        info["surface"] = {"vertices": int(len(surface.vertices)), "faces": int(len(surface.faces))}
    front = _shrinkage_front if options.method == "shrinkage" else _bending_front
    flat, cal, pattern, verdict = front(surface, options, profile, st, info)
    if not verdict.ok and verdict.searched and not options.allow_infeasible:
        from .pattern.density import DesignRefused

        raise DesignRefused(verdict)  # one line: which limit, and what would be needed
    try:
        refuse_oversize(pattern, profile)
    except UserError as exc:  # fourdmesh.pieces.design splits a design that does not fit
        from .pieces.design import TooLarge

        raise TooLarge(str(exc)) from None
    # The prediction needs only the pattern: it runs on the second core beside toolpaths and G-code.
    with Background(_predict, pattern, profile) if options.simulate else contextlib.nullcontext() as sim:
        toolpaths, lines, est = _back_end(pattern, profile, st, design_title(options, surface), info)
        simulation, texts = None, None
        if sim is not None:
            with st.stage("simulate"):  # what the design waits for it, not its own time
                simulation, more, texts = sim.result()
                info.update(more)
    st.done()
    return DesignResult(options=options, profile=profile, title=design_title(options, surface),
                        surface_source=surface.source or str(surface_or_path), flat=flat, pattern=pattern,
                        toolpaths=toolpaths, gcode=lines, estimate=est, calibration=cal,
                        timings=st.timings, stage_info=info, verdict=verdict, simulation=simulation,
                        simulation_texts=texts)


def predict_morph(pattern: Pattern, profile, info: dict):
    """The triggered shape as the simulation predicts it, with the default load test.

    A design is only worth printing if it becomes the surface, so every design says how far its
    predicted shape lands. A failure of the prediction must not cost the user a valid design:
    it is recorded (with its cause) in the report, and ``fourdmesh simulate OUTDIR --debug``
    reproduces it with the traceback.
    """
    from .simulate.run import simulate_pattern

    try:  # the default load test is wanted, not required: one that cannot apply keeps the prediction
        return simulate_pattern(pattern, profile, load_test=True, load_test_required=False)
    except UserError:
        raise
    except Exception as exc:  # noqa: BLE001 - see the docstring
        info["simulation_error"] = f"{type(exc).__name__}: {exc}"
        return None


def _predict(pattern: Pattern, profile) -> tuple[object, dict, tuple | None]:
    """predict_morph, with what it records in ``info`` and the texts of its files (it may run in a
    child process, where they cost the design no time)."""
    info: dict = {}
    simulation, texts = predict_morph(pattern, profile, info), None
    if simulation is not None:
        from .simulate.output import output_files

        try:
            texts = (simulation, output_files(simulation, pictures=False))
        except Exception:  # noqa: BLE001 - write_outputs makes them again, and says what is wrong
            texts = None
    return simulation, info, texts


def design_title(options: DesignOptions, surface) -> str:
    """--title, else a name made from the surface's source."""
    if options.title:
        return options.title
    from .mesh.io import FORMATS

    # A mesh file is named by its stem ("cap.stl" and "/x/cap.stl" alike); a sample by its description.
    src = Path(surface.source or "")
    name = src.stem if src.suffix.lower().lstrip(".") in FORMATS else surface.source
    return f"{name or 'surface'} ({options.method})"


# Without --edge-length/--faces (shrinkage) or --net-spacing (bending), fourdmesh.pattern.density
# searches the beam length: the finest that is feasible within the fidelity bound.
# (The earlier "lengthen until feasible" factors, kept for callers that still use them.)
AUTO_EDGE_FACTORS = (1.0, 1.25, 1.5, 1.8, 2.2)


def _search_rows(verdict) -> list[dict]:
    return [{"edge_length_mm": t.length_mm, "edges": t.edges, "infeasible": t.infeasible,
             "deviation_mm": t.deviation_mm, "deviation_pct": t.deviation_pct, "worst_ratio": t.worst_ratio}
            for t in verdict.tries]


def _search_note(what: str, verdict) -> str:
    return (f"{what} searched fine to coarse within the fidelity bound ({verdict.max_deviation_mm:.2f} mm): " +
            "; ".join(f"{t.length_mm:.1f} mm -> {t.infeasible} infeasible of {t.edges}, "
                      f"deviation {t.deviation_mm:.1f} mm" for t in verdict.tries) +
            f"; decided by {verdict.decided_by}")


def _density_info(info: dict, fid, verdict, pattern) -> None:
    info["fidelity"] = fid.as_dict()
    info["density"] = {k: v for k, v in verdict.as_dict().items() if k != "tries"}
    if fid.max_mm > verdict.max_deviation_mm:  # a length the user gave (a search never takes one)
        pattern.notes.append(f"the beams stray {fid.max_mm:.2f} mm ({fid.max_pct:.1f} % of the diagonal) from the "
                             f"surface, beyond --max-deviation {verdict.max_deviation_mm:.2f} mm: shorter beams "
                             "(a finer net) would follow it better")


def _shrinkage_front(surface, options, profile, st, info):
    from dataclasses import asdict, replace

    from .pattern.density import FINER_FACTORS, SEARCH_FACTORS, search_density
    from .pattern.fidelity import diagonal_mm, max_deviation_mm, shrinkage_fidelity
    from .flatten.layout import budget_layout
    from .flatten.shrinkage import flatten_shrinkage
    from .mesh.decimation import decimate, default_edge_length_mm, outline_deviation_mm, prepare_decimation

    with st.stage("calibration"):
        cal = shrinkage_parameters(profile, options)
    auto = options.edge_length_mm is None and options.faces is None
    base = default_edge_length_mm(surface)
    first: list = []  # the first try's mesh and the input's face count
    prepared: dict = {}  # per input (the surface, the first try's mesh): what decimating it again reuses

    def try_one(length):
        with st.stage("decimate"):
            # Longer beams are decimated from the first try's mesh, not the (large) input again.
            # Shorter ones (the fidelity bound's finer tries) start again from the input.
            coarser = bool(first) and length >= first[2]
            source = first[0] if coarser else surface
            if coarser not in prepared:
                prepared[coarser] = prepare_decimation(source)
            mesh, dec = decimate(source, edge_length_mm=length, faces=options.faces, prepared=prepared[coarser])
            if not first:
                first.extend((mesh, dec.faces_before, length))
            elif coarser:  # DecimationStats of the input, not of the first try's mesh
                dec = replace(dec, faces_before=first[1],
                              outline_deviation_mm=outline_deviation_mm(surface, mesh, prepared.get(False)))
        # The fidelity of this mesh needs nothing of what follows: on the second core meanwhile.
        fidelity = Background(shrinkage_fidelity, surface, mesh)
        with fidelity:  # cancelled if flattening or actuating fails
            with st.stage("flatten"):
                # SCP, then the layout that spends the shrink budget where each edge has room.
                laid, layout = budget_layout(flatten_shrinkage(mesh), mesh.faces, cal.alpha, options.beam_width_mm,
                                             profile)
                flat, turn = orient_for_bed(laid, profile, options.beam_width_mm)
            with st.stage("actuate"):  # the figures only: the chosen try's blocks are cut after the search
                pattern = actuate_with_calibration(flat, cal, options, profile, blocks=False)
                # A try whose every edge is feasible (or a length the user gave) is the one the search
                # keeps unless it strays beyond the bound: its blocks are cut now, while the other core
                # is still measuring that, rather than after the search.
                cut = fidelity.forked and bool(len(flat.edges)) and (not auto or bool(pattern.feasible.all()))
                if cut:
                    pattern = actuate_with_calibration(flat, cal, options, profile)
            with st.stage("fidelity"):  # what the design waits for it
                fid = fidelity.result()
        return pattern, dec, turn, mesh, layout, fid, cut

    def measure(out):
        return out[5]

    bound = max_deviation_mm(options.max_deviation, "shrinkage", surface.vertices)
    lengths = [base * f for f in SEARCH_FACTORS] if auto else [options.edge_length_mm or 0.0]
    finer = [base * f for f in FINER_FACTORS if base * f >= 2 * options.beam_width_mm]
    out, fid, verdict = search_density(lengths, try_one, measure, bound, method="shrinkage",
                                       diagonal_mm=diagonal_mm(surface.vertices), given=not auto, finer=finer)
    pattern, dec, info["turned_on_bed_rad"], _, layout, _, cut = out
    if not cut:
        with st.stage("actuate"):
            pattern = actuate_with_calibration(pattern.flat, cal, options, profile)
    info["decimate"] = dec.as_report()
    flat = pattern.flat
    info["flatten"] = flat.info.as_report()  # flat.info: the flattening's ShrinkageStats
    info["layout"] = asdict(layout)
    _density_info(info, fid, verdict, pattern)
    if auto:
        info["edge_length_search"] = _search_rows(verdict)
        if len(verdict.tries) > 1:
            pattern.notes.append(_search_note("beam length", verdict))
    return flat, cal, pattern, verdict


def actuate_with_calibration(flat, cal, options, profile, *, blocks: bool = True) -> Pattern:
    """Shrinkage actuators for ``flat`` with the calibration's alpha; its source and warnings on the pattern.
    ``blocks`` False: the per-edge figures only (``actuate_shrinkage``'s)."""
    from .pattern.actuate import actuate_shrinkage

    pattern = actuate_shrinkage(flat, alpha=cal.alpha, layer_height_mm=cal.layer_height_mm,
                                beam_width_mm=options.beam_width_mm, beam_height_mm=options.beam_height_mm,
                                profile=profile, blocks=blocks)
    pattern.params.update(source=cal.source, calibrated=cal.calibrated)
    pattern.notes.extend(getattr(cal, "warnings", ()))
    return pattern


def _bending_front(surface, options, profile, st, info):
    from .pattern.actuate import actuate_bending
    from .pattern.density import SEARCH_FACTORS, search_density
    from .pattern.fidelity import bending_fidelity, diagonal_mm, max_deviation_mm
    from .flatten.chebyshev import flatten_bending, spacing_range_mm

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

    def measure(out):
        with st.stage("fidelity"):
            return bending_fidelity(surface, out[0].flat)

    auto = options.net_spacing_mm is None
    if auto:
        with st.stage("chebyshev net"):
            # From what the needed bend per mm of actuator room allows up to the widest spacing
            # the net takes (never one that flatten_bending's own check refuses).
            finest, widest = spacing_range_mm(surface, theta_max=max(t for _, t in cal.points),
                                              beam_width_mm=options.beam_width_mm, profile=profile)
        spacings = sorted({math.floor(min(finest * f, widest) * 1000) / 1000 for f in SEARCH_FACTORS})
    else:
        spacings = [options.net_spacing_mm]
    bound = max_deviation_mm(options.max_deviation, "bending", surface.vertices)
    out, fid, verdict = search_density(spacings, try_one, measure, bound, method="bending",
                                       diagonal_mm=diagonal_mm(surface.vertices), given=not auto)
    pattern, spacing, info["turned_on_bed_rad"] = out
    flat = pattern.flat
    info["chebyshev"] = flat.info.as_report()  # flat.info: the net's BendingStats, spacing_mm the one tried
    _density_info(info, fid, verdict, pattern)
    pattern.params.update(source=cal.source, calibrated=cal.calibrated)
    pattern.notes.extend(getattr(cal, "warnings", ()))
    pattern.notes.extend(flat.info.notes)  # the net's own warnings (curvature, unplaced)
    if auto:
        info["net_spacing_search"] = _search_rows(verdict)
        if len(verdict.tries) > 1:
            pattern.notes.append(_search_note("net spacing", verdict))
    return flat, cal, pattern, verdict


def _back_end(pattern: Pattern, profile, st: _Stages, title: str, info: dict):
    from .fabrication.gcode import build_gcode
    from .fabrication.placement import place_on_bed
    from .fabrication.toolpath import plan_toolpaths

    with st.stage("toolpaths"):
        local = plan_toolpaths(pattern, profile)
    with st.stage("place"):
        placed = place_on_bed(local, profile)
        # place_on_bed translates: pattern.json's pattern-frame coordinates + offset = bed.
        offset = _first_point(placed) - _first_point(local)
        info["placement"] = {"offset_mm": [round(float(v), 4) for v in offset],
                             "bed_extent_mm": _bead_extent(placed)}
    with st.stage("gcode + estimate"):
        # build_gcode estimates the program for its header and M73 lines (fourdmesh.fabrication.estimate);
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
