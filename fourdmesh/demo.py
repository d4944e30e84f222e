"""`fourdmesh demo`: the main job on built-in defaults, end to end, with nothing to install or plug in.

::

    samples.leaf_lampshade() -> run_design (shrinkage) -> write_outputs(OUTDIR)
        -> the job file -> a simulated printer (python -m fake_printer, started for the purpose)

The design is the real one (the whole pattern, its preview and report land in OUTDIR). The
print goes to the simulated printer through the same job manager as ``fourdmesh print``. A
pattern of this size is a few hundred thousand lines -- hours on a printer, minutes even on
the simulated one, which is bound by the serial exchange rather than by motion -- so by default
the demo prints the first few layers (the job file is those layers followed by the profile's
end G-code, so the printer finishes cooled and parked); ``layers=None`` prints everything.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .errors import UserError
from .fsutil import atomic_writer

DEMO_DIR = "fourdmesh-demo"
DEMO_PROFILE = "stacker_s4"
# Real seconds per simulated second: the simulated printer's own motion for the whole pattern
# (40,789 simulated seconds: it stops at every corner, as its model has no junction speeds)
# then takes 20 s, under the time the serial exchange needs for the pattern's ~436k lines, so
# the screen still shows heating and realistic pacing without making anyone wait for motion.
# (At 0.002, the scale before the exchange got faster, motion alone took 82 s: more than the
# exchange, and with the design and the heating more than the demo's 90 s.)
DEFAULT_TIME_SCALE = 0.0005
DEFAULT_LAYERS = None  # the whole print; --layers N for a quick look
# Heaters of the simulated printer, degrees per REAL second: a few seconds of "heating" on the
# screen (a real hotend takes a minute or two), whatever the time scale.
FAKE_HEAT_RATE_C_PER_S = 60.0
# The simulated board's serial buffers: Marlin's largest documented RX_BUFFER_SIZE and a
# BUFSIZE of 32 (Configuration_adv.h allows both; 32-bit boards often run so), instead of the
# 128 bytes and 4 commands of a stock 8-bit board. Each read and write then carries tens of
# lines, not three: the host and the simulated printer spend their time on lines, not on
# waking each other, and the whole pattern prints in about a minute instead of three. Host and
# printer agree on them (demo_profile), so every byte is still counted against the real buffer.
FAKE_RX_BUFFER_BYTES = 2048
FAKE_COMMAND_BUFFER = 32


@dataclass(frozen=True)
class DemoDesign:
    outputs: dict[str, Path]      # pattern.gcode, pattern.json, preview.svg, report.txt, report.json
    report: dict
    infeasible_edges: int


@dataclass(frozen=True)
class DemoJob:
    path: Path                    # what is sent to the printer
    layers: int                   # layers of the pattern in it
    layers_total: int
    commands_left_out: bool       # True when only the first layers are printed


def design_demo(outdir, profile, *, progress=None) -> DemoDesign:
    """Design the built-in leaf lampshade with the shrinkage method and write every output."""
    from .design import DesignOptions, run_design, write_outputs
    from .mesh.samples import leaf_lampshade

    options = DesignOptions(method="shrinkage", title="leaf lampshade (fourdmesh demo)")
    result = run_design(leaf_lampshade(), options, profile, progress=progress)
    bad = int((~result.pattern.feasible).sum())
    # The demo must reach the printer; edges that cannot reach their target are listed in the
    # report (and said by the command), exactly as `fourdmesh design --allow-infeasible` does.
    outputs = write_outputs(result, outdir, gcode=True)
    return DemoDesign(outputs, result.report(), bad)


def layer_starts(lines) -> list[int]:
    """Index of the ``;LAYER_CHANGE`` block (or bare ``;LAYER:n``) that opens each layer."""
    starts: list[int] = []
    for i, line in enumerate(lines):
        if line.startswith(";LAYER:"):
            # The writer puts ;LAYER_CHANGE / ;Z: / ;HEIGHT: just before ;LAYER:n.
            j = i
            while j > 0 and lines[j - 1].startswith((";LAYER_CHANGE", ";Z:", ";HEIGHT:")):
                j -= 1
            starts.append(j)
    return starts


def demo_job(gcode_path, profile, out_path, *, layers: int | None = DEFAULT_LAYERS) -> DemoJob:
    """The job to print: all of ``gcode_path``, or its first ``layers`` layers and the end G-code."""
    gcode_path, out_path = Path(gcode_path), Path(out_path)
    lines = gcode_path.read_text(encoding="utf-8").splitlines()
    starts = layer_starts(lines)
    if not starts:
        raise UserError(f"{gcode_path}: no ;LAYER: marks; the demo cannot tell its layers apart")
    if layers is not None and layers < 1:
        raise UserError(f"--layers {layers}: print at least one layer (or 'all')")
    if layers is None or layers >= len(starts):
        return DemoJob(gcode_path, len(starts), len(starts), False)
    body = lines[: starts[layers]]
    end = [f"; fourdmesh demo: the first {layers} of {len(starts)} layers of {gcode_path.name}, "
           f"then the profile's end G-code"]
    if profile.process.retract_mm > 0:
        end.append(f"G1 E-{profile.process.retract_mm:g} F{profile.process.retract_feed_mm_min:g}")
    end += profile.render("end")
    with atomic_writer(out_path) as fh:
        fh.write("\n".join(body + end) + "\n")
    return DemoJob(out_path, layers, len(starts), True)


def demo_profile(profile=None):
    """The demo's printer profile: the Stacker S4's, with the simulated board's serial buffers."""
    from .profile import load_profile

    profile = profile or load_profile(DEMO_PROFILE)
    conn = profile.connection.model_copy(update=dict(rx_buffer_bytes=FAKE_RX_BUFFER_BYTES,
                                                     command_buffer=FAKE_COMMAND_BUFFER))
    return profile.model_copy(update=dict(connection=conn))


def fake_printer_args(time_scale: float, *, log_path=None) -> str:
    """Options of the simulated printer the demo starts (``--fake-args`` of ``fourdmesh print``)."""
    if not time_scale >= 0:
        raise UserError(f"--time-scale {time_scale}: give 0 (instant) or a positive factor")
    # --baud 0: the simulated link runs as fast as the host feeds it. Emulating the Stacker's
    # 250000 baud would hold the demo to ~600 lines/s (7 min for the leaf) for no lesson;
    # `fourdmesh print --port fake` keeps the profile's baud for honest figures.
    args = (f"--baud 0 --time-scale {time_scale:g} --heat-rate {FAKE_HEAT_RATE_C_PER_S:g} "
            f"--rx-buffer {FAKE_RX_BUFFER_BYTES} --bufsize {FAKE_COMMAND_BUFFER}")
    if log_path is not None:
        args += f" --log {Path(log_path)}"
    return args
