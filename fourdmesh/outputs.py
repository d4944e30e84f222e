"""The files a design writes: pattern.json, the report, the preview, the G-code and the prediction,
published all or nothing (staged beside OUTDIR, synced, then moved in)."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .errors import UserError

if TYPE_CHECKING:
    from .design import DesignResult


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
    from .pattern.actuate import room_mm

    l0 = flat.flat_length_mm
    room = room_mm(p)
    edges = []
    for e, (a, b) in enumerate(flat.edges):
        row = {"index": e, "vertices": [int(a), int(b)], "l0_mm": round(float(l0[e]), 5),
               "l1_mm": round(float(flat.target_length_mm[e]), 5),
               "actuator_length_mm": round(float(p.actuator_length_mm[e]), 5),
               "required": float(p.required_mm[e]), "available": float(p.available_mm[e]),
               "room_mm": round(float(room[e]), 5),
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
    from .report import jsonable

    return jsonable(value)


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
    from .overlap import paused_gc

    with paused_gc():
        return _write_outputs(result, Path(outdir), gcode)


def _write_outputs(result: DesignResult, outdir: Path, gcode: bool | None) -> dict[str, Path]:
    from .pattern.preview import svg_text
    from .report import format_report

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
    contents.update(simulation_files(result))
    # Whatever OUTDIR holds from an earlier design and this one does not rewrite would describe that
    # design: pieces.json (fourdmesh print reads it first), its G-code, its prediction and pictures.
    stale = [name for name in ("pattern.gcode", "simulation.json", "predicted.obj") if name not in contents]
    return publish_outputs(outdir, contents, remove=("pieces.json", *stale, *SIMULATE_PICTURES))


# Drawn by ``fourdmesh simulate`` only; a new design makes an earlier drawing stale.
SIMULATE_PICTURES = ("predicted.png", "load_test.png")


def simulation_files(result: DesignResult) -> dict[str, str]:
    """simulation.json and predicted.obj of a design (the pictures are ``fourdmesh simulate``'s:
    drawing them costs more than the prediction itself)."""
    if result.simulation is None:
        return {}
    made = getattr(result, "simulation_texts", None)
    if made is not None and made[0] is result.simulation:  # made beside the design's other stages
        return dict(made[1])
    from .simulate.output import output_files

    return output_files(result.simulation, pictures=False)


def publish_outputs(outdir: Path, contents: dict[str, str], remove=(), last=()) -> dict[str, Path]:
    """Write ``contents`` (name -> text; a name may hold a subfolder) into ``outdir`` all or nothing:
    every file staged and synced next to it first, then moved in (the names in ``last`` after
    the others); the names in ``remove`` are deleted, and their folders when that empties them."""
    parent = outdir.absolute().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{outdir.name}.", suffix=".tmp", dir=parent))
    except OSError as exc:
        raise UserError(f"{outdir}: cannot write outputs there ({exc.strerror})") from None
    try:
        for name, text in contents.items():
            (stage / name).parent.mkdir(parents=True, exist_ok=True)
            with open(stage / name, "w", encoding="utf-8", newline="\n") as fh:
                fh.write(text)
                fh.flush()
                os.fsync(fh.fileno())
        written = {}
        for name in sorted(contents, key=lambda n: n in last):  # stable: otherwise in the given order
            (outdir / name).parent.mkdir(parents=True, exist_ok=True)
            os.replace(stage / name, outdir / name)
            written[name] = outdir / name
        for name in remove:
            with contextlib.suppress(FileNotFoundError):
                (outdir / name).unlink()
            with contextlib.suppress(OSError):
                if "/" in name:
                    (outdir / name).parent.rmdir()  # only when empty
        return written
    except OSError as exc:
        raise UserError(f"{outdir}: cannot write outputs ({exc.strerror or exc})") from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)
