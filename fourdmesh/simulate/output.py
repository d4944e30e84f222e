"""simulation.json, predicted.obj, predicted.png and load_test.png of a simulation (written atomically)."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from ..fsutil import write_bytes_atomic, write_text_atomic
from .run import FORMULATION, SimulationResult


def _r(a, nd=5):
    return np.round(np.asarray(a, float), nd).tolist()


def simulation_json(res: SimulationResult) -> dict:
    m = res.morph
    morph = {
        "formulation": FORMULATION,
        "nodes_mm": _r(res.predicted_mm),
        "frame": "target (vertices_3d) after the best rigid fit" if res.fit is not None else "simulation frame",
        "deviation_mm": None if res.fit is None else {"mean": round(res.fit.mean_mm, 5), "max": round(res.fit.max_mm, 5),
                                                      "rms": round(res.fit.rms_mm, 5)},
        "deviation_pct_of_diagonal": None if res.fit is None else {"mean": round(res.fit.mean_pct, 5),
                                                                   "max": round(res.fit.max_pct, 5)},
        "diagonal_mm": None if res.fit is None else round(res.fit.diagonal_mm, 5),
        "deviation_per_node_mm": None if res.fit is None else _r(res.fit.per_node_mm),
        "mirrored": None if res.fit is None else res.fit.mirrored,
        "branch": m.branch, "branch_energies_mj": m.branch_energies_mj, "energy_mj": m.energy_mj,
        "buckling_at_actuation": m.buckling_lambda, "converged": m.converged,
        "newton_iterations": m.newton_iterations, "ramp_steps": m.ramp_steps, "clamped_node": m.clamped_node,
        "gravity": res.gravity, "infeasible_edges": res.infeasible_edges,
        "rod_model": {"nodes": int(len(res.model_nodes_mm)), "elements": int(len(res.model_elements))},
        "time_s": round(m.time_s, 4),
    }
    out = {"format": 1, "method": res.method, "units": "mm, N, MPa",
           "material": {"E_mpa": res.material.e_mpa, "nu": res.material.nu,
                        "strength_mpa": res.material.strength_mpa, "source": res.material.source},
           "morph": morph, "load_test": None, "notes": res.notes}
    lt = res.load_test
    if lt is not None:
        fm, fr = lt.frame, lt.result
        out["load_test"] = {
            "model": "linear 3D Euler-Bernoulli space frame, 6 DOF per node",
            "nodes": _r(fm.nodes),
            "elements": [{"nodes": [int(a), int(b)], "width_mm": round(float(w), 5), "height_mm": round(float(h), 5),
                          "up": _r(u, 6)} for (a, b), w, h, u in zip(fm.elements, fm.width_mm, fm.height_mm, fm.up)],
            "E_mpa": fm.e_mpa, "nu": fm.nu,
            "support": lt.support, "supports": [int(s) for s in fm.supports],
            "at": lt.at, "total_load_n": lt.total_load_n,
            "loads": [{"node": int(nd), "force_n": _r(f, 6)} for nd, f in zip(fm.load_nodes, fm.load_forces_n)],
            "displacements_mm": _r(fr.displacements[:, :3], 7),
            "rotations_rad": _r(fr.displacements[:, 3:], 8),
            "max_displacement_mm": round(fr.max_displacement_mm, 6), "max_displacement_node": fr.max_displacement_node,
            "stress_mpa": _r(fr.stress_mpa, 5),
            "max_stress_mpa": round(fr.max_stress_mpa, 6), "max_stress_element": fr.max_stress_element,
            "stress": "|N|/A + |My|/Sy + |Mz|/Sz at the element ends (shear and torsion left out)",
            "strength_mpa": lt.strength_mpa, "safety_factor": round(lt.safety_factor, 4),
            "edge_utilisation": _r(lt.edge_utilisation, 5),
        }
    return out


def obj_text(res: SimulationResult) -> str:
    lines = ["# fourdmesh predicted morph: pattern.json vertex order, beams as lines", "o predicted"]
    lines += [f"v {x:.5f} {y:.5f} {z:.5f}" for x, y, z in res.predicted_mm]
    lines += [f"l {a + 1} {b + 1}" for a, b in res.edges]
    return "\n".join(lines) + "\n"


def _figure_png(res: SimulationResult, values: np.ndarray, label: str, title: str, cmap: str) -> bytes:
    # The object API with the Agg canvas: no pyplot global state, no display needed.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    from .fit import flat_triangles

    fig = Figure(figsize=(11, 5.2), dpi=90)
    FigureCanvasAgg(fig)
    p = res.predicted_mm
    segs = p[res.edges]
    vmax = float(np.max(values, initial=0.0)) or 1.0
    norm = Normalize(0.0, vmax)
    tri = flat_triangles(res.vertices_2d, res.edges) if res.target_mm is not None else np.zeros((0, 3), int)
    lo, hi = p.min(axis=0), p.max(axis=0)
    if res.target_mm is not None:
        lo, hi = np.minimum(lo, res.target_mm.min(axis=0)), np.maximum(hi, res.target_mm.max(axis=0))
    mid, half = (lo + hi) / 2, max(float(np.max(hi - lo)) / 2, 1e-6)
    for k, (elev, azim) in enumerate(((28, -60), (0, -90))):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        if len(tri):
            t = res.target_mm
            ax.plot_trisurf(t[:, 0], t[:, 1], t[:, 2], triangles=tri, color="0.6", alpha=0.25, linewidth=0, shade=False)
        lc = Line3DCollection(segs, cmap=cmap, norm=norm, linewidths=2.0)
        lc.set_array(values)
        ax.add_collection3d(lc)
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(mid[2] - half, mid[2] + half)
        ax.view_init(elev=elev, azim=azim)
        ax.set_xlabel("x mm")
        ax.set_ylabel("y mm")
        ax.set_zlabel("z mm")
        ax.set_title("perspective" if k == 0 else "side (along y)")
    fig.colorbar(ScalarMappable(norm=norm, cmap=cmap), ax=fig.axes, shrink=0.7, label=label)
    fig.suptitle(title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def predicted_png(res: SimulationResult) -> bytes:
    if res.fit is not None:
        dev = res.fit.per_node_mm
        per_beam = 0.5 * (dev[res.edges[:, 0]] + dev[res.edges[:, 1]])
        title = (f"predicted morph ({res.method}) on the target: deviation mean {res.fit.mean_mm:.2f} mm "
                 f"({res.fit.mean_pct:.2f} %), max {res.fit.max_mm:.2f} mm ({res.fit.max_pct:.2f} %)")
    else:
        per_beam = np.zeros(len(res.edges))
        title = f"predicted morph ({res.method}); the pattern has no target to compare with"
    return _figure_png(res, per_beam, "deviation from the target, mm", title, "viridis")


def load_test_png(res: SimulationResult) -> bytes:
    lt = res.load_test
    title = (f"load test: {lt.total_load_n:g} N at {lt.at}, {lt.support} held: max displacement "
             f"{lt.result.max_displacement_mm:.3f} mm, max stress {lt.result.max_stress_mpa:.2f} MPa, "
             f"safety factor {lt.safety_factor:.2f}")
    return _figure_png(res, lt.edge_utilisation, "utilisation (stress / strength)", title, "inferno_r")


def output_files(res: SimulationResult, *, pictures: bool = True) -> dict[str, str | bytes]:
    """name -> content (text, or PNG bytes) of every output, for a caller that publishes them itself."""
    files: dict[str, str | bytes] = {"simulation.json": json.dumps(simulation_json(res), indent=1) + "\n",
                                     "predicted.obj": obj_text(res)}
    if pictures:
        files["predicted.png"] = predicted_png(res)
        if res.load_test is not None:
            files["load_test.png"] = load_test_png(res)
    return files


def write_outputs(res: SimulationResult, outdir, *, pictures: bool = True) -> dict[str, Path]:
    """Write each output atomically into OUTDIR; returns name -> path."""
    outdir = Path(outdir)
    files = output_files(res, pictures=pictures)  # all made before any is written
    written = {}
    for name, content in files.items():
        if isinstance(content, bytes):
            write_bytes_atomic(outdir / name, content)
        else:
            write_text_atomic(outdir / name, content)
        written[name] = outdir / name
    return written
