"""Calibration coupons (4DMesh paper, Figures 5 and 13): their patterns, bed map and G-code.

Each coupon is a Pattern of passive ends and an actuator (with constraint layers on top for
bending), numbered by dots on its ends; a whole set prints at once.
:mod:`fourdmesh.calibration` is the entry point and re-exports this.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .data import Coupon, CouponSet, CouponSpec
from ..errors import UserError
from ..pattern.model import Block, BlockKind, FlatMesh, Layer, Pattern, Toolpaths


# -- coupons ---------------------------------------------------------------------------
#
# A coupon is the paper's sample (60 x 7.3 x 4 mm): a passive end block at each end
# (raster across the beam), an actuator block in the middle (raster along it); bending
# coupons put perpendicular CONSTRAINT layers over the bottom actuator layers. Coupons lie
# along x in a grid, one row per parameter value and one column per copy where the bed
# allows. Coupon number N carries N small dots on top of its passive ends (ceil(N/2) on
# the left, the rest on the right): a count readable in any orientation, after the
# coupons are off the bed and mixed up, that does not touch the actuator.

GAP_X_MM = 10.0
GAP_Y_MM = 6.0


@dataclass(frozen=True)
class _Grid:
    columns: int
    rows: int
    pitch_x_mm: float
    pitch_y_mm: float

    def cell(self, index: int) -> tuple[int, int]:
        """(row, column), both 1-based, of the index-th coupon (row-major from the front-left)."""
        return index // self.columns + 1, index % self.columns + 1


def _grid(profile, n: int, per_row: int, length_mm: float, width_mm: float) -> _Grid:
    xmin, ymin, xmax, ymax = profile.printable_xy_mm
    fit_columns = int((xmax - xmin + GAP_X_MM) // (length_mm + GAP_X_MM))
    if fit_columns < 1:
        raise UserError(f"a {length_mm:g} mm coupon is longer than the {xmax - xmin:g} mm printable width "
                        f"of {profile.name}; use a shorter --length")
    columns = min(per_row, fit_columns, n)
    rows = -(-n // columns)
    depth = rows * (width_mm + GAP_Y_MM) - GAP_Y_MM
    if depth > ymax - ymin:
        raise UserError(f"{n} coupons need {columns * (length_mm + GAP_X_MM) - GAP_X_MM:g} x {depth:g} mm, "
                        f"more than the {xmax - xmin:g} x {ymax - ymin:g} mm printable on {profile.name}; "
                        f"print fewer --copies or fewer values")
    return _Grid(columns, rows, length_mm + GAP_X_MM, width_mm + GAP_Y_MM)


def _rect(x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1]], dtype=float)


def _dot_slots(profile, passive_end_mm: float, width_mm: float) -> list[tuple[float, float]]:
    """Lower-left corners of the dot positions on a left passive end, outer end first."""
    line = profile.process.line_width_mm
    size, pitch, margin = 2 * line, 3 * line, line / 2
    # Keep a line width clear of the actuator: the toolpath stage overlaps blocks there.
    along = int((passive_end_mm - 2 * margin - line - size) // pitch) + 1
    across = int((width_mm - 2 * margin - size) // pitch) + 1
    if along < 1 or across < 1:
        return []
    y_first = (width_mm - ((across - 1) * pitch + size)) / 2
    return [(margin + i * pitch, y_first + j * pitch) for i in range(along) for j in range(across)]


def dot_size_mm(profile) -> float:
    return 2 * profile.process.line_width_mm


def _coupon_blocks(profile, spec: CouponSpec, origin: tuple[float, float], geometry: dict,
                   edge: int) -> list[Block]:
    x0, y0 = origin
    length, width, passive = geometry["length_mm"], geometry["width_mm"], geometry["passive_end_mm"]
    n, across, along = spec.n_layers, math.pi / 2, 0.0
    blocks = [
        Block(BlockKind.PASSIVE, _rect(x0, y0, x0 + passive, y0 + width), (0, n), across, edge=edge),
        Block(BlockKind.PASSIVE, _rect(x0 + length - passive, y0, x0 + length, y0 + width), (0, n), across,
              edge=edge),
    ]
    middle = _rect(x0 + passive, y0, x0 + length - passive, y0 + width)
    k = spec.actuator_layers if spec.actuator_layers is not None else n
    blocks.append(Block(BlockKind.ACTUATOR, middle, (0, k), along, edge=edge))
    if k < n:
        blocks.append(Block(BlockKind.CONSTRAINT, middle, (k, n), across, edge=edge))
    blocks += _dot_blocks(profile, spec, origin, geometry, edge)
    return blocks


def _dot_blocks(profile, spec: CouponSpec, origin, geometry, edge: int) -> list[Block]:
    slots = _dot_slots(profile, geometry["passive_end_mm"], geometry["width_mm"])
    size, n = dot_size_mm(profile), spec.n_layers
    x0, y0 = origin
    out = []
    for side, count in (("left", spec.dots_left), ("right", spec.dots_right)):
        for sx, sy in slots[:count]:
            # Mirror the left-end slots onto the right end so both fill from the outer end.
            bx = x0 + sx if side == "left" else x0 + geometry["length_mm"] - sx - size
            out.append(Block(BlockKind.PASSIVE, _rect(bx, y0 + sy, bx + size, y0 + sy + size),
                             (n, n + 1), 0.0, edge=edge))
    return out


def _check_layer_height(profile, layer_height_mm: float, height_mm: float) -> int:
    if not 0 < layer_height_mm <= profile.nozzle_diameter_mm:
        raise UserError(f"layer height {layer_height_mm:g} mm: must be over 0 and at most the "
                        f"{profile.nozzle_diameter_mm:g} mm nozzle of {profile.name}")
    n_layers = max(2, round(height_mm / layer_height_mm))
    if n_layers * layer_height_mm > profile.build_volume.z_mm:
        raise UserError(f"coupons {height_mm:g} mm high do not fit under {profile.build_volume.z_mm:g} mm")
    return n_layers


def _check_geometry(profile, length_mm, width_mm, height_mm, passive_end_mm, copies, values) -> None:
    for name, value in (("length_mm", length_mm), ("width_mm", width_mm), ("height_mm", height_mm),
                        ("passive_end_mm", passive_end_mm)):
        if not value > 0:
            raise UserError(f"coupon {name.removesuffix('_mm')} {value:g} mm: must be positive")
    if length_mm - 2 * passive_end_mm < 5 * profile.process.line_width_mm:
        raise UserError(f"coupons {length_mm:g} mm long with {passive_end_mm:g} mm passive ends leave no "
                        f"room for an actuator; make them longer")
    if width_mm < 3 * profile.process.line_width_mm:
        raise UserError(f"coupons {width_mm:g} mm wide are under three {profile.process.line_width_mm:g} mm lines")
    if copies < 1:
        raise UserError(f"--copies {copies}: print at least one copy of each coupon")
    if not values:
        raise UserError("give at least one value to test")
    if len(set(values)) != len(values):
        raise UserError(f"values {', '.join(f'{v:g}' for v in values)}: each value once (use --copies to repeat)")
    capacity = 2 * len(_dot_slots(profile, passive_end_mm, width_mm))
    if copies * len(values) > capacity:
        raise UserError(f"{copies * len(values)} coupons but their passive ends carry at most {capacity} "
                        f"identification dots; print fewer --copies or values, or longer passive ends")


def _coupon_set(profile, kind: str, rows: list[tuple[float, int | None, int]], copies: int,
                geometry: dict) -> tuple[CouponSet, _Grid]:
    """rows: (layer_height_mm, actuator_layers, n_layers) per tested value, in order."""
    grid = _grid(profile, len(rows) * copies, copies, geometry["length_mm"], geometry["width_mm"])
    coupons = {}
    for index in range(len(rows) * copies):
        layer_height, actuator_layers, n_layers = rows[index // copies]
        number = index + 1
        row, column = grid.cell(index)
        coupons[f"C{number}"] = CouponSpec(
            number=number, layer_height_mm=layer_height, n_layers=n_layers, actuator_layers=actuator_layers,
            replicate=index % copies + 1, row=row, column=column,
            dots_left=-(-number // 2), dots_right=number // 2)
    return CouponSet(kind=kind, coupons=coupons, **geometry), grid


def coupon_patterns(profile, coupon_set: CouponSet) -> list[Pattern]:
    """One Pattern per layer height in the set (a Pattern has one layer height)."""
    geometry = {k: getattr(coupon_set, k) for k in ("length_mm", "width_mm", "passive_end_mm")}
    by_height: dict[float, list[Coupon]] = {}
    for coupon in coupon_set.ordered():
        by_height.setdefault(coupon.spec.layer_height_mm, []).append(coupon)
    columns = max(spec.column for spec in coupon_set.coupons.values())
    pitch_x, pitch_y = coupon_set.length_mm + GAP_X_MM, coupon_set.width_mm + GAP_Y_MM
    patterns = []
    for layer_height, group in by_height.items():
        blocks, vertices = [], []
        for edge, coupon in enumerate(group):
            s = coupon.spec
            # Row 1 at the front (small y); the layout is centred on the bed later.
            origin = ((s.column - 1) * pitch_x, (s.row - 1) * pitch_y)
            blocks += _coupon_blocks(profile, s, origin, geometry, edge)
            mid_y = origin[1] + coupon_set.width_mm / 2
            vertices += [(origin[0], mid_y), (origin[0] + coupon_set.length_mm, mid_y)]
        patterns.append(_pattern(coupon_set, group, blocks, np.array(vertices), layer_height, columns))
    return patterns


def _pattern(coupon_set: CouponSet, group: list[Coupon], blocks: list[Block], vertices: np.ndarray,
             layer_height_mm: float, columns: int) -> Pattern:
    m = len(group)
    kind = coupon_set.kind
    n_layers = max(c.spec.n_layers for c in group)
    flat = FlatMesh(
        method=kind, vertices=vertices, edges=np.arange(2 * m).reshape(m, 2),
        target_length_mm=np.full(m, coupon_set.length_mm), bend_angle_rad=np.zeros(m),
        info={"coupons": [c.id for c in group]})
    return Pattern(
        flat=flat, blocks=blocks, beam_width_mm=coupon_set.width_mm,
        beam_height_mm=n_layers * layer_height_mm, layer_height_mm=layer_height_mm,
        n_layers=n_layers + 1,  # + the layer of identification dots
        actuator_length_mm=np.full(m, coupon_set.actuator_length_mm),
        required_mm=np.zeros(m), available_mm=np.full(m, coupon_set.actuator_length_mm),
        feasible=np.ones(m, dtype=bool),
        params={"calibration": kind, "coupons": [c.id for c in group],
                "actuator_layers": [c.spec.actuator_layers for c in group], "grid_columns": columns},
        notes=[f"{kind} calibration coupons {', '.join(c.id for c in group)}"])


def shrinkage_coupons(profile, *, layer_heights=(0.1, 0.15, 0.2, 0.25, 0.3), copies: int = 3,
                      length_mm: float = 60.0, width_mm: float = 7.3, height_mm: float = 4.0,
                      passive_end_mm: float = 12.0) -> tuple[list[Pattern], CouponSet]:
    """The shrinkage coupon set (paper Fig. 5): one Pattern per layer height, and its map."""
    values = [float(v) for v in layer_heights]
    _check_geometry(profile, length_mm, width_mm, height_mm, passive_end_mm, copies, values)
    rows = [(lh, None, _check_layer_height(profile, lh, height_mm)) for lh in values]
    geometry = dict(length_mm=length_mm, width_mm=width_mm, height_mm=height_mm, passive_end_mm=passive_end_mm)
    coupon_set, _ = _coupon_set(profile, "shrinkage", rows, copies, geometry)
    return coupon_patterns(profile, coupon_set), coupon_set


def bending_coupons(profile, *, actuator_layers=(2, 4, 6, 8, 10), copies: int = 3,
                    layer_height_mm: float | None = None, length_mm: float = 60.0, width_mm: float = 7.3,
                    height_mm: float = 4.0, passive_end_mm: float = 12.0) -> tuple[list[Pattern], CouponSet]:
    """The bending coupon set (paper Fig. 13), all at one layer height: [Pattern] and its map.

    The layer height defaults to the profile's, the one its designs print with: theta per
    actuator layer depends on how thick a layer is.
    """
    layer_height = float(layer_height_mm if layer_height_mm is not None else profile.process.layer_height_mm)
    counts = [int(k) for k in actuator_layers]
    _check_geometry(profile, length_mm, width_mm, height_mm, passive_end_mm, copies, counts)
    n_layers = _check_layer_height(profile, layer_height, height_mm)
    for k in counts:
        if not 1 <= k < n_layers:
            raise UserError(f"{k} actuator layers: must be 1 to {n_layers - 1} for coupons of {n_layers} "
                            f"layers ({height_mm:g} mm at {layer_height:g} mm), leaving a constraint layer")
    rows = [(layer_height, k, n_layers) for k in counts]
    geometry = dict(length_mm=length_mm, width_mm=width_mm, height_mm=height_mm, passive_end_mm=passive_end_mm)
    coupon_set, _ = _coupon_set(profile, "bending", rows, copies, geometry)
    return coupon_patterns(profile, coupon_set), coupon_set


def coupon_map_text(coupon_set: CouponSet, shift=None) -> str:
    """The numbered position map (seen from the front of the printer) and the coupon list."""
    specs = coupon_set.coupons
    rows = max(s.row for s in specs.values())
    columns = max(s.column for s in specs.values())
    grid = [["" for _ in range(columns)] for _ in range(rows)]
    for cid, s in specs.items():
        grid[s.row - 1][s.column - 1] = cid
    lines = [f"{coupon_set.kind} coupons, {coupon_set.length_mm:g} x {coupon_set.width_mm:g} x "
             f"{coupon_set.height_mm:g} mm ({coupon_set.passive_end_mm:g} mm passive ends, "
             f"{coupon_set.actuator_length_mm:g} mm {'actuator' if coupon_set.kind == 'shrinkage' else 'bent section'}), "
             f"bed seen from above, back at the top:"]
    for r in range(rows - 1, -1, -1):
        lines.append("  back " if r == rows - 1 else "       " if r else "  front")
        lines[-1] = f"{lines[-1]:7s} " + " ".join(f"[{c or '':^5s}]" for c in grid[r])
    lines.append("coupon number N = the count of dots on its two passive ends (left + right)")
    for coupon in coupon_set.ordered():
        at = ""
        if shift is not None:
            x0, y0, x1, y1 = coupon_bed_rect(coupon_set, coupon.id, shift)
            at = f" at x {x0:.1f}-{x1:.1f}, y {y0:.1f}-{y1:.1f} mm"
        lines.append(f"  {coupon.describe()}{at}")
    return "\n".join(lines)


# -- one print for several layer heights ---------------------------------------------------
#
# A Pattern has one layer height, but a user wants the whole shrinkage set in one print.
# Each layer height's coupons are planned on their own and the layers are merged by
# height: at every z the nozzle prints whatever layers of any group end there, lowest
# first, so it never moves below a top it has already printed. Two groups' layers that end
# at the same z stay separate Layers (each with its own height, which the extrusion uses).


def coupon_toolpaths(patterns: list[Pattern], profile) -> Toolpaths:
    """Plan each coupon Pattern and stack all their layers by z (pattern frame)."""
    from ..fabrication.toolpath import plan_toolpaths

    layers: list[Layer] = []
    for group, pattern in enumerate(patterns):
        for layer in plan_toolpaths(pattern, profile).layers:
            layers.append((round(layer.z_mm, 6), group, layer))
    layers.sort(key=lambda item: (item[0], item[1]))
    return Toolpaths(layers=[Layer(index=i, z_mm=z, height_mm=layer.height_mm, paths=layer.paths)
                             for i, (z, _, layer) in enumerate(layers)])


def write_coupons(path, patterns: list[Pattern], coupon_set: CouponSet, profile):
    """Coupon G-code for one print, centred on the bed (atomic).

    Returns (G-code summary, (dx, dy)): the shift from the pattern frame to the bed, which
    :func:`coupon_map_text` turns into bed positions.
    """
    from ..fabrication.gcode import write_gcode
    from ..fabrication.placement import part_extent, place_on_bed

    planned = coupon_toolpaths(patterns, profile)
    toolpaths = place_on_bed(planned, profile)
    before, after = part_extent(planned), part_extent(toolpaths)
    shift = (after[0] - before[0], after[1] - before[1])
    heights = sorted({c.layer_height_mm for c in coupon_set.coupons.values()})
    meta = {"calibration": coupon_set.kind, "coupons": len(coupon_set.coupons),
            "layer_heights_mm": ",".join(f"{h:g}" for h in heights)}
    if coupon_set.kind == "bending":
        counts = sorted({c.actuator_layers for c in coupon_set.coupons.values()})
        meta["actuator_layers"] = ",".join(str(k) for k in counts)
    summary = write_gcode(path, toolpaths, profile, title=f"fourdmesh {coupon_set.kind} calibration coupons",
                          meta=meta)
    return summary, shift


def coupon_bed_rect(coupon_set: CouponSet, cid: str, shift=(0.0, 0.0)) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of a coupon's body on the bed, given the placement shift."""
    spec = coupon_set.coupons[cid]
    x0 = (spec.column - 1) * (coupon_set.length_mm + GAP_X_MM) + shift[0]
    y0 = (spec.row - 1) * (coupon_set.width_mm + GAP_Y_MM) + shift[1]
    return x0, y0, x0 + coupon_set.length_mm, y0 + coupon_set.width_mm
