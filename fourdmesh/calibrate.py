"""Calibration: coupons, measured results, monotone curve fits, and what the designs use.

The 4DMesh paper calibrates two curves per printer and material and warns that they differ
from machine to machine (``seed`` paper, Figures 5 and 13):

* shrinkage ratio alpha (final / initial length of an actuator block) versus the actuator's
  layer thickness -- the shrinkage method prints at the thickness with the smallest alpha;
* bending performance theta (radians of bend per mm of bi-component length) versus the number
  of actuator layers under the constraint layers -- the bending method picks the layer count
  that reaches the mesh's largest bend and varies the bi-component length.

The flow of this module::

    shrinkage_coupons / bending_coupons -> (Patterns, CouponSet) -> coupon_toolpaths -> G-code
    CouponSet + typed values -> parse_measurement -> record_measurements -> calibration YAML
    calibration YAML -> load_calibration -> shrinkage_fit / bending_fit -> CurveFit
    CurveFit -> shrinkage_choice / bending_curve -> the design pipeline

One YAML file per printer and material lives in ``fsutil.data_dir() / "calibration"``; every
session (the coupon set that was printed, when, and what was measured) is kept, re-calibrating
appends a session, and the fits use the most recent measured session of each kind.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Iterable, Literal, Mapping

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from . import defaults
from .errors import ProfileError, UserError
from .fsutil import atomic_writer, data_dir
from .pattern import Block, BlockKind, FlatMesh, Layer, Pattern, Toolpaths

ENV_CALIBRATION = "FOURDMESH_CALIBRATION"
Kind = Literal["shrinkage", "bending"]
KINDS: tuple[str, ...] = ("shrinkage", "bending")

# The paper's best actuator keeps 78 % of its length. An alpha under 0.5 would mean the
# actuator lost half its length: that is a mis-measurement (a broken-off passive end, cm
# typed for mm), not PLA, so such a value is refused rather than stored.
ALPHA_MIN_PLAUSIBLE = 0.5
# A bent section's arc may come out a little longer than printed (the perpendicular
# constraint layers grow slightly along the beam as they shrink across it); more than this
# is a mis-measurement.
ARC_GROWTH_TOLERANCE = 0.05
# Resolution of a caliper and of a protractor: the smallest disagreement between points
# that counts as real when copies give no spread of their own.
LENGTH_RESOLUTION_MM = 0.1
ANGLE_RESOLUTION_DEG = 1.0

DEFAULT_SOURCE = "fourdmesh/defaults.py (4DMesh paper Fig. {fig}, PolyMax PLA on a Stacker S4)"


# -- the calibration file --------------------------------------------------------------


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class CouponSpec(_Strict):
    """One coupon of a set: its printing parameters and where it sits in the bed grid."""

    number: int = Field(ge=1)
    layer_height_mm: float = Field(gt=0)
    n_layers: int = Field(ge=2)
    actuator_layers: int | None = Field(None, ge=1, description="bending: parallel layers under the constraint")
    replicate: int = Field(1, ge=1, description="which copy of its parameter set (1, 2, 3...)")
    row: int = Field(ge=1, description="bed grid row, 1 at the front")
    column: int = Field(ge=1, description="bed grid column, 1 at the left")
    dots_left: int = Field(ge=0, description="identification dots on the left passive end")
    dots_right: int = Field(ge=0, description="identification dots on the right passive end")

    @model_validator(mode="after")
    def _bending_fits(self) -> "CouponSpec":
        if self.dots_left + self.dots_right != self.number:
            raise ValueError(f"dots_left: coupon C{self.number} carries {self.number} dots in all")
        if self.actuator_layers is not None and self.actuator_layers >= self.n_layers:
            raise ValueError(f"actuator_layers {self.actuator_layers} leaves no constraint layer "
                             f"in {self.n_layers} layers")
        return self


class CouponSet(_Strict):
    """A printed set of coupons (the coupon map): shared geometry plus one entry per coupon."""

    kind: Kind
    length_mm: float = Field(gt=0)
    width_mm: float = Field(gt=0)
    height_mm: float = Field(gt=0)
    passive_end_mm: float = Field(gt=0, description="length of each passive end block")
    coupons: dict[str, CouponSpec]

    @model_validator(mode="after")
    def _consistent(self) -> "CouponSet":
        if self.actuator_length_mm <= 0:
            raise ValueError("passive_end_mm: two passive ends leave no actuator in the coupon length")
        if not self.coupons:
            raise ValueError("coupons: a coupon set needs at least one coupon")
        for cid, spec in self.coupons.items():
            if cid != f"C{spec.number}":
                raise ValueError(f"coupons.{cid}: the id of coupon number {spec.number} is C{spec.number}")
            if (spec.actuator_layers is None) != (self.kind == "shrinkage"):
                raise ValueError(f"coupons.{cid}.actuator_layers: given exactly for bending coupons")
        return self

    @property
    def actuator_length_mm(self) -> float:
        return self.length_mm - 2 * self.passive_end_mm

    def coupon(self, cid: str) -> "Coupon":
        key = cid.strip().upper()
        if key not in self.coupons:
            raise UserError(f"no coupon {cid!r} in this {self.kind} set; its coupons are "
                            f"{_id_range(self.coupons)}")
        return Coupon(id=key, kind=self.kind, spec=self.coupons[key], length_mm=self.length_mm,
                      passive_end_mm=self.passive_end_mm)

    def ordered(self) -> list["Coupon"]:
        return [self.coupon(cid) for cid in sorted(self.coupons, key=lambda c: self.coupons[c].number)]


@dataclass(frozen=True)
class Coupon:
    """A coupon with the printed lengths a measurement is checked against."""

    id: str
    kind: str
    spec: CouponSpec
    length_mm: float
    passive_end_mm: float

    @property
    def actuator_length_mm(self) -> float:
        return self.length_mm - 2 * self.passive_end_mm

    @property
    def x(self) -> float:
        """The curve's abscissa: layer thickness (shrinkage) or actuator layers (bending)."""
        return float(self.spec.layer_height_mm if self.kind == "shrinkage" else self.spec.actuator_layers)

    def describe(self) -> str:
        s = self.spec
        what = (f"{s.layer_height_mm:g} mm layers" if self.kind == "shrinkage"
                else f"{s.actuator_layers} actuator layers")
        left, right = s.dots_left, s.dots_right
        return f"{self.id} ({what}, copy {s.replicate}; {left}+{right} dots; row {s.row}, column {s.column})"


class Measurement(_Strict):
    """What was measured on one coupon after triggering (units in the names)."""

    final_length_mm: float | None = Field(None, gt=0, description="shrinkage: overall final length")
    angle_deg: float | None = Field(None, ge=0, le=360, description="bending: angle between the end tangents")
    chord_mm: float | None = Field(None, gt=0, description="bending: chord of the bent section")
    height_mm: float | None = Field(None, ge=0, description="bending: height of its arc over the chord")


class Session(_Strict):
    kind: Kind
    printed: dt.datetime | None = Field(None, description="when the coupon G-code was made")
    measured: dt.datetime | None = Field(None, description="when the measurements were recorded")
    coupon_set: CouponSet
    measurements: dict[str, Measurement] = {}
    note: str = ""

    @model_validator(mode="after")
    def _measurements_fit(self) -> "Session":
        if self.coupon_set.kind != self.kind:
            raise ValueError(f"coupon_set.kind: a {self.coupon_set.kind} set in a {self.kind} session")
        for cid, m in self.measurements.items():
            if cid not in self.coupon_set.coupons:
                raise ValueError(f"measurements.{cid}: no such coupon in coupon_set "
                                 f"({_id_range(self.coupon_set.coupons)})")
            problem = check_measurement(self.coupon_set.coupon(cid), m)
            if problem:
                raise ValueError(f"measurements.{cid}.{problem[0]}: {problem[1]}")
        return self


class CalibrationFile(_Strict):
    format: Literal[1] = 1
    profile: str = Field(min_length=1)
    material: str = Field(min_length=1)
    sessions: list[Session] = []


def _id_range(coupons: dict) -> str:
    numbers = sorted(spec.number for spec in coupons.values())
    return f"C{numbers[0]}..C{numbers[-1]}" if len(numbers) > 1 else f"C{numbers[0]}"


# -- where the file lives --------------------------------------------------------------


def profile_stem(profile) -> str:
    """The profile's file stem (``stacker_s4``), or its name made file-safe."""
    if getattr(profile, "source", ""):
        return Path(profile.source).stem
    return re.sub(r"[^a-z0-9]+", "_", profile.name.lower()).strip("_") or "printer"


def material_key(profile, material: str | None = None) -> str:
    name = (material if material is not None else profile.material.name).strip().lower()
    if not re.fullmatch(r"[a-z0-9][a-z0-9_.+-]{0,39}", name):
        raise UserError(f"material {name!r}: use letters, digits and - _ . + (e.g. 'pla', 'petg')")
    return name


def calibration_path(profile, *, material: str | None = None, path=None) -> Path:
    """``path``, else ``$FOURDMESH_CALIBRATION``, else the user data folder's file."""
    if path is not None:
        return Path(path)
    if os.environ.get(ENV_CALIBRATION):
        return Path(os.environ[ENV_CALIBRATION])
    return data_dir() / "calibration" / f"{profile_stem(profile)}-{material_key(profile, material)}.yaml"


def _explicit(path) -> bool:
    return path is not None or bool(os.environ.get(ENV_CALIBRATION))


# -- load and save ---------------------------------------------------------------------


def _describe(exc: ValidationError) -> str:
    # A misspelt field is both unknown and (under its right name) missing: name the spelling.
    err = sorted(exc.errors(), key=lambda e: e["type"] != "extra_forbidden")[0]
    where = ".".join(str(p) for p in err["loc"])
    msg = err["msg"].removeprefix("Value error, ")
    inner = re.match(r"^([\w.]+): (.*)$", msg) if err["type"] == "value_error" else None
    if inner:
        where, msg = ".".join(p for p in (where, inner.group(1)) if p), inner.group(2)
    if err["type"] == "extra_forbidden":
        msg = "unknown field (check the spelling)"
    elif err["type"] == "missing":
        msg = "required field is missing"
    more = f" (and {len(exc.errors()) - 1} more)" if len(exc.errors()) > 1 else ""
    return f"field '{where or '(file)'}': {msg}{more}"


def load_calibration(path) -> CalibrationFile:
    """Read and validate a calibration file; any problem is one ProfileError line."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ProfileError(f"{path}: no such calibration file (run `fourdmesh calibrate record`)") from None
    except UnicodeDecodeError:
        raise ProfileError(f"{path}: not a text file; a calibration is YAML") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise ProfileError(f"{path}: YAML syntax error{at}: {getattr(exc, 'problem', None) or 'invalid YAML'}"
                           ) from None
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read ({exc.strerror})") from None
    if data is None:
        raise ProfileError(f"{path}: the file is empty; remove it, or record measurements with "
                           f"`fourdmesh calibrate record`")
    if not isinstance(data, dict):
        raise ProfileError(f"{path}: a calibration is a YAML mapping (format, profile, material, "
                           f"sessions), not {type(data).__name__}")
    try:
        return CalibrationFile.model_validate(data)
    except ValidationError as exc:
        raise ProfileError(f"{path}: {_describe(exc)}; fix or remove the file") from None


def calibration_to_yaml(cal: CalibrationFile) -> str:
    data = cal.model_dump(mode="json", exclude_none=True)
    head = (f"# fourdmesh calibration of {cal.profile} with {cal.material}: every measurement session,\n"
            f"# oldest first. Written by `fourdmesh calibrate`; `fourdmesh calibrate show` reads it.\n")
    # Flow style for the leaves: one line per coupon and per measurement.
    return head + yaml.safe_dump(data, sort_keys=False, width=200, default_flow_style=None)


def save_calibration(path, cal: CalibrationFile) -> Path:
    path = Path(path)
    with atomic_writer(path) as fh:
        fh.write(calibration_to_yaml(cal))
    return path


def _open_for_update(profile, material, path) -> tuple[Path, CalibrationFile]:
    cal_path = calibration_path(profile, material=material, path=path)
    if cal_path.exists():
        cal = load_calibration(cal_path)
        _check_owner(cal_path, cal, profile, material)
    else:
        cal = CalibrationFile(profile=profile_stem(profile), material=material_key(profile, material))
    return cal_path, cal


def _check_owner(cal_path: Path, cal: CalibrationFile, profile, material) -> None:
    want = (profile_stem(profile), material_key(profile, material if material is not None else cal.material))
    if (cal.profile, cal.material) != want:
        raise ProfileError(f"{cal_path}: it calibrates {cal.profile} with {cal.material}, not "
                           f"{want[0]} with {want[1]}; pick the right --calibration file or --profile")


def _now() -> dt.datetime:
    return dt.datetime.now(dt.timezone.utc).replace(microsecond=0)


# -- measurements ----------------------------------------------------------------------
#
# Shrinkage coupon: passive end (p) | actuator (a) | passive end (p), printed length
# L0 = 2p + a. In hot water the actuator becomes alpha * a long; the passive ends, whose
# raster runs across the beam, shrink across it but keep their length along it (paper,
# "Material Mechanism - Shrinkage Actuator"). So the measured overall length is
#     L_final = 2p + alpha * a        =>        alpha = (L_final - 2p) / a.
# Measuring the whole coupon, not the actuator alone, is what a caliper can do reliably
# (the block interfaces are invisible after triggering).
#
# Bending coupon: the same layout, the middle block a bi-component (actuator layers under
# perpendicular constraint layers). Its passive ends stay straight, so the angle between
# them is the bend of the bi-component section; theta = radians(angle) / a per printed mm,
# the quantity the design divides by (l = theta_b / theta).


def alpha_of(coupon: Coupon, final_length_mm: float) -> float:
    """Shrinkage ratio of the coupon's actuator block from its measured overall length."""
    return (final_length_mm - 2 * coupon.passive_end_mm) / coupon.actuator_length_mm


def arc_angle_deg(chord_mm: float, height_mm: float) -> float:
    """Angle between the end tangents of a circular arc of the given chord and height.

    For an arc of central angle phi, height / (chord / 2) = tan(phi / 4); this holds for
    arcs beyond a half circle too (height > chord / 2), up to a full circle.
    """
    return math.degrees(4 * math.atan2(2 * height_mm, chord_mm))


def arc_length_mm(chord_mm: float, height_mm: float) -> float:
    phi = math.radians(arc_angle_deg(chord_mm, height_mm))
    if phi < 1e-9:
        return chord_mm
    radius = (chord_mm**2 / 4 + height_mm**2) / (2 * height_mm)
    return radius * phi


def bend_angle_deg(m: Measurement) -> float:
    if m.angle_deg is not None:
        return m.angle_deg
    return arc_angle_deg(m.chord_mm, m.height_mm)


def theta_of(coupon: Coupon, m: Measurement) -> float:
    """Bending performance of the coupon, radians per printed mm of bi-component length."""
    return math.radians(bend_angle_deg(m)) / coupon.actuator_length_mm


def check_measurement(coupon: Coupon, m: Measurement) -> tuple[str, str] | None:
    """(field, problem) when ``m`` is impossible for ``coupon``, else None."""
    if coupon.kind == "shrinkage":
        return _check_shrinkage(coupon, m)
    return _check_bending(coupon, m)


def _check_shrinkage(coupon: Coupon, m: Measurement) -> tuple[str, str] | None:
    if m.final_length_mm is None or any(v is not None for v in (m.angle_deg, m.chord_mm, m.height_mm)):
        return ("final_length_mm", "a shrinkage coupon is measured by its final length in mm, and only that")
    length = m.final_length_mm
    if length > coupon.length_mm:
        return ("final_length_mm", f"{length:g} mm is longer than the {coupon.length_mm:g} mm printed; "
                                   f"a coupon only shrinks (measure end to end, in mm)")
    shortest = 2 * coupon.passive_end_mm + ALPHA_MIN_PLAUSIBLE * coupon.actuator_length_mm
    if length < shortest:
        return ("final_length_mm", f"{length:g} mm is shorter than the plausible minimum {shortest:g} mm "
                                   f"(its actuator would keep under {ALPHA_MIN_PLAUSIBLE:.0%} of its length); "
                                   f"measure again, in mm")
    return None


def _check_bending(coupon: Coupon, m: Measurement) -> tuple[str, str] | None:
    if m.final_length_mm is not None:
        return ("final_length_mm", "a bending coupon is measured by an angle or a chord and height")
    if m.angle_deg is not None:
        if m.chord_mm is not None or m.height_mm is not None:
            return ("angle_deg", "give the angle or the chord and height, not both")
        return None
    if m.chord_mm is None or m.height_mm is None:
        return ("angle_deg", "give the bend angle in degrees, or both chord_mm and height_mm")
    printed = coupon.actuator_length_mm
    if m.chord_mm > printed:
        return ("chord_mm", f"a chord of {m.chord_mm:g} mm is longer than the {printed:g} mm bent section "
                            f"printed (measure between the two passive ends)")
    arc = arc_length_mm(m.chord_mm, m.height_mm)
    if arc > printed * (1 + ARC_GROWTH_TOLERANCE):
        return ("height_mm", f"chord {m.chord_mm:g} mm and height {m.height_mm:g} mm make an arc of {arc:.1f} mm, "
                             f"longer than the {printed:g} mm printed; measure again, in mm")
    if arc < printed * ALPHA_MIN_PLAUSIBLE:
        return ("chord_mm", f"chord {m.chord_mm:g} mm and height {m.height_mm:g} mm make an arc of {arc:.1f} mm, "
                            f"under half the {printed:g} mm printed; measure the whole bent section, in mm")
    return None


_NUMBER = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"


def _number(text: str, units: tuple[str, ...], what: str) -> float:
    s = text.strip().lower()
    for unit in units:
        if s.endswith(unit):
            s = s[: -len(unit)].strip()
            break
    if not re.fullmatch(_NUMBER, s):
        raise UserError(f"{what}: {text.strip()!r} is not a number")
    value = float(s)
    if not math.isfinite(value):
        raise UserError(f"{what}: {text.strip()!r} is not a finite number")
    return value


def parse_measurement(coupon: Coupon, text: str) -> Measurement:
    """A typed value for ``coupon`` as a checked Measurement; UserError (one line) if bad.

    Shrinkage: the final length in mm (``46.8`` or ``46.8mm``). Bending: the angle in
    degrees (``35``, ``35deg``), or ``chord,height`` in mm (``40.5,6.2``).
    """
    where = f"{coupon.id}"
    if coupon.kind == "shrinkage":
        m = _build(where, final_length_mm=_number(text, ("mm",), f"{where}: final length"))
    elif "," in text:
        chord_text, _, height_text = text.partition(",")
        chord = _number(chord_text, ("mm",), f"{where}: chord")
        height = _number(height_text, ("mm",), f"{where}: height")
        m = _build(where, chord_mm=chord, height_mm=height)
    else:
        m = _build(where, angle_deg=_number(text, ("deg", "°", "degrees"), f"{where}: angle"))
    problem = check_measurement(coupon, m)
    if problem:
        raise UserError(f"{where}: {problem[1]}")
    return m


def _build(where: str, **values: float) -> Measurement:
    for name, value in values.items():
        unit = "degrees" if name.endswith("_deg") else "mm"
        label = name.rsplit("_", 1)[0].replace("_", " ")
        if name == "angle_deg" and not 0 <= value <= 360:
            raise UserError(f"{where}: an angle of {value:g} degrees is outside 0-360")
        if name == "height_mm" and value < 0:
            raise UserError(f"{where}: a height of {value:g} mm is negative")
        if name in ("final_length_mm", "chord_mm") and value <= 0:
            raise UserError(f"{where}: a {label} of {value:g} {unit} is not positive")
    return Measurement(**values)


def validate_measurement(kind: str, coupon: Coupon, text: str) -> float:
    """The value the fit uses (final length in mm, or bend angle in degrees); UserError if bad.

    The CLI's prompt and the TUI's entry field both call this, so they refuse the same values.
    """
    if kind != coupon.kind:
        raise UserError(f"{coupon.id} is a {coupon.kind} coupon, not a {kind} one")
    m = parse_measurement(coupon, text)
    return m.final_length_mm if kind == "shrinkage" else bend_angle_deg(m)


def prompt_for(coupon: Coupon) -> str:
    """The question asked for one coupon, with its unit."""
    if coupon.kind == "shrinkage":
        return (f"{coupon.describe()}: final length in mm (printed {coupon.length_mm:g} mm; "
                f"Enter to skip): ")
    return (f"{coupon.describe()}: bend angle in degrees, or chord,height in mm of the "
            f"{coupon.actuator_length_mm:g} mm bent section (Enter to skip): ")


def parse_assignments(coupon_set: CouponSet, items: Iterable[str]) -> dict[str, Measurement]:
    """``["C1=46.8", "C2=47.1"]`` -> checked measurements; the first bad one is a UserError."""
    out: dict[str, Measurement] = {}
    for item in items:
        cid, sep, value = item.partition("=")
        if not sep or not cid.strip():
            raise UserError(f"{item!r}: write each measurement as COUPON=VALUE, e.g. C1=46.8")
        coupon = coupon_set.coupon(cid)
        if coupon.id in out:
            raise UserError(f"{coupon.id} is given twice")
        out[coupon.id] = parse_measurement(coupon, value)
    return out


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


# -- fits ------------------------------------------------------------------------------
#
# Both curves are monotone in the paper (thinner layers shrink more; more actuator layers
# bend more) and are measured at a handful of points with a few copies each. Fitting them:
#   1. average the copies at each point (mean, sample spread, count);
#   2. isotonic regression (pool adjacent violators, weighted by copy count) in the
#      direction that fits better -- a least-squares monotone fit with no shape assumed
#      beyond monotonicity, which five points cannot support;
#   3. a monotone cubic (PCHIP) through the isotonic values: smooth, never overshoots,
#      stays monotone, and passes through the averages when they are already monotone.
# Uncertainty at a point = sqrt(sem^2 + rms^2): the copies' standard error plus the residual
# spread the monotone fit leaves; linear in between. A point whose average departs from the
# fit by more than twice its own spread (or the instrument's resolution) is inconsistent.


@dataclass(frozen=True)
class CurvePoint:
    x: float
    mean: float
    std: float  # sample spread of the copies (0 for one copy)
    n: int  # copies measured (0 for a documented default)
    fitted: float
    sigma: float  # uncertainty of the fitted value


@dataclass(frozen=True)
class CurveFit:
    quantity: str  # "alpha" | "theta_rad_per_mm"
    x_name: str  # "layer_height_mm" | "actuator_layers"
    points: tuple[CurvePoint, ...]
    increasing: bool
    residual_rms: float
    warnings: tuple[str, ...] = ()
    source: str = ""

    @property
    def x_range(self) -> tuple[float, float]:
        return self.points[0].x, self.points[-1].x

    def value(self, x: float, *, allow_extrapolation: bool = False) -> float:
        """The fitted value at ``x``; outside the measured range only when allowed."""
        lo, hi = self.x_range
        xs = np.array([p.x for p in self.points])
        ys = np.array([p.fitted for p in self.points])
        if lo - 1e-9 <= x <= hi + 1e-9:
            if len(xs) == 1:
                return float(ys[0])
            from scipy.interpolate import PchipInterpolator

            return float(PchipInterpolator(xs, ys)(min(max(x, lo), hi)))
        if not allow_extrapolation:
            raise UserError(f"{x_label(self.x_name, x)} is outside the measured range {lo:g}-{hi:g} of "
                            f"{self.source or 'the calibration'}; calibrate there, or force extrapolation")
        if len(xs) == 1:
            return float(ys[0])
        # Beyond the data a straight line along the end secant: a cubic's end behaviour is noise.
        i = (0, 1) if x < lo else (-2, -1)
        slope = (ys[i[1]] - ys[i[0]]) / (xs[i[1]] - xs[i[0]])
        end = 0 if x < lo else -1
        return float(ys[end] + slope * (x - xs[end]))

    def sigma_at(self, x: float) -> float:
        xs = [p.x for p in self.points]
        return float(np.interp(x, xs, [p.sigma for p in self.points]))

    def quality(self, scale: float = 1.0, unit: str = "") -> str:
        """One line: how much data, which way, and how well a monotone curve explains it."""
        n = sum(p.n for p in self.points)
        if n == 0:
            return "documented defaults, not measured"
        pooled = _pooled_std(self.points) * scale
        unit = f" {unit}" if unit else ""
        return (f"{len(self.points)} points from {n} coupons, {'rising' if self.increasing else 'falling'}; "
                f"residual rms {self.residual_rms * scale:.3g}{unit}, copy spread {pooled:.3g}{unit}")


def x_label(x_name: str, x: float) -> str:
    return f"{x:g} mm layers" if x_name == "layer_height_mm" else f"{x:g} actuator layers"


def _pava(y: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Weighted least-squares non-decreasing fit (pool adjacent violators)."""
    blocks: list[list[float]] = []  # [value, weight, count]
    for yi, wi in zip(y, w):
        blocks.append([float(yi), float(wi), 1])
        while len(blocks) > 1 and blocks[-2][0] > blocks[-1][0]:
            v2, w2, c2 = blocks.pop()
            v1, w1, c1 = blocks.pop()
            blocks.append([(v1 * w1 + v2 * w2) / (w1 + w2), w1 + w2, c1 + c2])
    return np.concatenate([np.full(c, v) for v, _, c in blocks])


def _pooled_std(points) -> float:
    dof = sum(max(p.n - 1, 0) for p in points)
    if dof == 0:
        return 0.0
    return math.sqrt(sum(max(p.n - 1, 0) * p.std**2 for p in points) / dof)


def fit_curve(samples: dict[float, list[float]], *, quantity: str, x_name: str, expect_increasing: bool,
              resolution: float, source: str = "") -> CurveFit:
    """Monotone fit of ``{x: [values of the copies]}`` (see the comment above)."""
    xs = sorted(x for x, v in samples.items() if v)
    if not xs:
        raise ValueError("no samples to fit")
    means = np.array([np.mean(samples[x]) for x in xs])
    stds = np.array([np.std(samples[x], ddof=1) if len(samples[x]) > 1 else 0.0 for x in xs])
    counts = np.array([len(samples[x]) for x in xs], dtype=float)
    up = _pava(means, counts)
    down = -_pava(-means, counts)
    sse_up, sse_down = float(np.sum(counts * (means - up) ** 2)), float(np.sum(counts * (means - down) ** 2))
    increasing = sse_up < sse_down - 1e-15 or (abs(sse_up - sse_down) <= 1e-15 and expect_increasing)
    fitted = up if increasing else down
    rms = math.sqrt(float(np.sum(counts * (means - fitted) ** 2) / np.sum(counts)))
    raw = [CurvePoint(float(x), float(m), float(s), int(n), float(f), 0.0)
           for x, m, s, n, f in zip(xs, means, stds, counts, fitted)]
    pooled = _pooled_std(raw)
    points = tuple(
        CurvePoint(p.x, p.mean, p.std, p.n, p.fitted,
                   math.sqrt(((p.std if p.n > 1 else pooled) ** 2) / p.n + rms**2)) for p in raw)
    warnings = _fit_warnings(points, increasing, expect_increasing, resolution, pooled, quantity, x_name)
    return CurveFit(quantity, x_name, points, increasing, rms, tuple(warnings), source)


def _fit_warnings(points, increasing, expect_increasing, resolution, pooled, quantity, x_name) -> list[str]:
    out = []
    label = x_name.replace("_mm", "").replace("_", " ")
    if len(points) < 3:
        out.append(f"only {len(points)} {label} value{'s' if len(points) > 1 else ''} measured: the {quantity} "
                   f"curve needs at least 3 to show its trend")
    bad = []
    for p in points:
        spread = max((p.std if p.n > 1 else pooled) / math.sqrt(p.n), resolution)
        if abs(p.mean - p.fitted) > 2 * spread:
            bad.append(f"{p.x:g}")
    if bad:
        out.append(f"{quantity} is not monotone beyond the copies' spread at {label} {', '.join(bad)}: "
                   f"check those coupons' numbers and measurements, or print them again")
    if len(points) > 1 and increasing != expect_increasing and len({p.fitted for p in points}) > 1:
        trend = "rises" if increasing else "falls"
        out.append(f"{quantity} {trend} with {label}, against the paper's trend; check the coupon numbering")
    return out


def _latest_measured(cal: CalibrationFile | None, kind: str) -> tuple[int, Session] | None:
    if cal is None:
        return None
    for index in range(len(cal.sessions) - 1, -1, -1):
        if cal.sessions[index].kind == kind and cal.sessions[index].measurements:
            return index, cal.sessions[index]
    return None


def _session_label(path, index: int, session: Session) -> str:
    when = session.measured.date().isoformat() if session.measured else "undated"
    return f"calibration {path} (session {index + 1}, measured {when}, {len(session.measurements)} coupons)"


def shrinkage_fit(cal: CalibrationFile | None, *, path="") -> CurveFit | None:
    """alpha versus layer thickness from the latest measured shrinkage session, or None."""
    found = _latest_measured(cal, "shrinkage")
    if found is None:
        return None
    index, session = found
    samples: dict[float, list[float]] = {}
    for cid, m in session.measurements.items():
        coupon = session.coupon_set.coupon(cid)
        samples.setdefault(coupon.x, []).append(alpha_of(coupon, m.final_length_mm))
    resolution = LENGTH_RESOLUTION_MM / session.coupon_set.actuator_length_mm
    return fit_curve(samples, quantity="alpha", x_name="layer_height_mm", expect_increasing=True,
                     resolution=resolution, source=_session_label(path, index, session))


def bending_fit(cal: CalibrationFile | None, *, path="") -> tuple[CurveFit, float] | None:
    """(theta versus actuator layers, the coupons' layer height) from the latest bending session."""
    found = _latest_measured(cal, "bending")
    if found is None:
        return None
    index, session = found
    samples: dict[float, list[float]] = {}
    for cid, m in session.measurements.items():
        coupon = session.coupon_set.coupon(cid)
        samples.setdefault(coupon.x, []).append(theta_of(coupon, m))
    layer_height = next(iter(session.coupon_set.coupons.values())).layer_height_mm
    resolution = math.radians(ANGLE_RESOLUTION_DEG) / session.coupon_set.actuator_length_mm
    fit = fit_curve(samples, quantity="theta_rad_per_mm", x_name="actuator_layers", expect_increasing=True,
                    resolution=resolution, source=_session_label(path, index, session))
    return fit, layer_height


def default_shrinkage_fit() -> CurveFit:
    pts = sorted(defaults.DEFAULT_SHRINKAGE_RATIO.items())
    return CurveFit("alpha", "layer_height_mm", tuple(CurvePoint(x, y, 0.0, 0, y, 0.0) for x, y in pts),
                    True, 0.0, (), DEFAULT_SOURCE.format(fig=5))


def default_bending_fit() -> CurveFit:
    pts = sorted(defaults.DEFAULT_BENDING_RAD_PER_MM.items())
    return CurveFit("theta_rad_per_mm", "actuator_layers",
                    tuple(CurvePoint(float(x), y, 0.0, 0, y, 0.0) for x, y in pts), True, 0.0, (),
                    DEFAULT_SOURCE.format(fig=13))


# -- what the designs use ----------------------------------------------------------------


@dataclass(frozen=True)
class ShrinkageChoice:
    """The shrinkage method's printing parameter: a layer thickness and its alpha."""

    layer_height_mm: float
    alpha: float
    source: str
    calibrated: bool
    alpha_sigma: float = 0.0  # uncertainty of alpha (0 for the defaults)
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class BendingCurve:
    """theta (rad per mm of bi-component length) at each calibrated actuator layer count."""

    points: tuple[tuple[int, float], ...]
    layer_height_mm: float
    source: str
    calibrated: bool
    sigma: tuple[float, ...] = ()  # uncertainty of each point's theta
    warnings: tuple[str, ...] = ()


def _read_if_any(profile, material, path) -> tuple[Path, CalibrationFile | None]:
    """The calibration in force; None when there is none. An explicit path must exist."""
    cal_path = calibration_path(profile, material=material, path=path)
    if not cal_path.exists() and not _explicit(path):
        return cal_path, None
    cal = load_calibration(cal_path)
    _check_owner(cal_path, cal, profile, material)
    return cal_path, cal


def shrinkage_choice(profile, *, path=None, material=None, allow_extrapolation: bool = False,
                     layer_height_mm: float | None = None) -> ShrinkageChoice:
    """The layer thickness with the smallest shrinkage ratio and its alpha (the paper's choice).

    ``layer_height_mm`` asks for alpha at that thickness instead; outside the measured range
    it is refused unless ``allow_extrapolation``. Without a calibration: the documented
    defaults, ``calibrated=False``.
    """
    cal_path, cal = _read_if_any(profile, material, path)
    fit = shrinkage_fit(cal, path=cal_path)
    calibrated = fit is not None
    if fit is None:
        fit = default_shrinkage_fit()
        why = "no calibration file" if cal is None else f"no shrinkage measurements in {cal_path}"
        source = f"uncalibrated ({why}): documented defaults of {fit.source}; run `fourdmesh calibrate shrinkage`"
    else:
        source = fit.source
    if layer_height_mm is None:
        best = min(fit.points, key=lambda p: (p.fitted, p.mean, -p.x))
        x, alpha, sigma = best.x, best.fitted, best.sigma
    else:
        x = float(layer_height_mm)
        alpha, sigma = fit.value(x, allow_extrapolation=allow_extrapolation), fit.sigma_at(x)
        lo, hi = fit.x_range
        if not lo - 1e-9 <= x <= hi + 1e-9:
            source += f"; alpha EXTRAPOLATED to {x:g} mm beyond the measured {lo:g}-{hi:g} mm"
    if not 0 < alpha < 1:
        raise UserError(f"shrinkage ratio {alpha:.3f} at {x:g} mm layers is not between 0 and 1 "
                        f"({source}); recalibrate")
    return ShrinkageChoice(layer_height_mm=x, alpha=float(alpha), source=source, calibrated=calibrated,
                           alpha_sigma=float(sigma), warnings=fit.warnings)


def bending_curve(profile, *, path=None, material=None) -> BendingCurve:
    """The bending performance curve the bending method picks its layer count from.

    Calibrated: the monotone fit's values at the measured layer counts, so a larger count
    never bends less. Without a calibration: the documented defaults, ``calibrated=False``.
    """
    cal_path, cal = _read_if_any(profile, material, path)
    found = bending_fit(cal, path=cal_path)
    if found is None:
        fit = default_bending_fit()
        why = "no calibration file" if cal is None else f"no bending measurements in {cal_path}"
        return BendingCurve(points=tuple((int(p.x), p.fitted) for p in fit.points),
                            layer_height_mm=defaults.DEFAULT_BENDING_LAYER_HEIGHT_MM,
                            source=f"uncalibrated ({why}): documented defaults of {fit.source}; "
                                   f"run `fourdmesh calibrate bending`",
                            calibrated=False, sigma=tuple(0.0 for _ in fit.points))
    fit, layer_height = found
    return BendingCurve(points=tuple((int(p.x), float(p.fitted)) for p in fit.points),
                        layer_height_mm=layer_height, source=fit.source, calibrated=True,
                        sigma=tuple(p.sigma for p in fit.points), warnings=fit.warnings)


# -- recording ---------------------------------------------------------------------------


def add_coupon_session(profile, coupon_set: CouponSet, *, path=None, material=None,
                       now: dt.datetime | None = None) -> Path:
    """Remember a coupon set that was just made, so `record` knows what it measures."""
    cal_path, cal = _open_for_update(profile, material, path)
    session = Session(kind=coupon_set.kind, printed=now or _now(), coupon_set=coupon_set)
    return save_calibration(cal_path, cal.model_copy(update={"sessions": [*cal.sessions, session]}))


@dataclass(frozen=True)
class RecordTarget:
    """What `calibrate record` measures: a coupon set, and what of it is already measured."""

    coupon_set: CouponSet
    description: str
    # What a partly measured session already holds: kept as stored, not asked again, but part
    # of the curve a screen draws while the rest is typed.
    stored: Mapping[str, Measurement] = field(default_factory=dict)

    @property
    def measured(self) -> frozenset[str]:
        return frozenset(self.stored)

    def to_ask(self) -> list[Coupon]:
        return [c for c in self.coupon_set.ordered() if c.id not in self.measured]

    def refuse_stored(self, coupon_ids: Iterable[str]) -> None:
        """A value for a coupon this session already holds is refused, not turned into a new session.

        Storing it would start a session of just the re-typed coupons, and the fits follow the
        newest session: one corrected value would silently replace every other measurement.
        """
        again = [cid for cid in coupon_ids if cid in self.stored]
        if again:
            cid = again[0]
            held = measurement_text(self.coupon_set.coupon(cid), self.stored[cid]).split(" -> ")[0]
            left = ", ".join(c.id for c in self.to_ask()) or "none"
            raise UserError(f"{cid}: already stored in this session ({held}); values are never replaced. "
                            f"Give only the coupons not yet measured ({left}), or print a new coupon set "
                            f"to measure again; nothing stored")


def record_target(profile, kind: str, *, path=None, material=None) -> RecordTarget:
    """The latest coupon set of ``kind`` (made by `calibrate shrinkage|bending`), else the default set."""
    if kind not in KINDS:
        raise UserError(f"calibrate record: {kind!r} is not one of {', '.join(KINDS)}")
    cal_path = calibration_path(profile, material=material, path=path)
    cal = load_calibration(cal_path) if cal_path.exists() else None
    sessions = [s for s in (cal.sessions if cal else []) if s.kind == kind]
    if not sessions:
        make = shrinkage_coupons if kind == "shrinkage" else bending_coupons
        return RecordTarget(make(profile)[1], f"the default {kind} coupon set (none made yet in {cal_path})")
    latest = sessions[-1]
    done, total = len(latest.measurements), len(latest.coupon_set.coupons)
    if done == 0:
        state = "printed, not yet measured"
    elif done < total:
        state = f"{done} of {total} coupons measured; asking for the rest"
        return RecordTarget(latest.coupon_set, f"the latest {kind} coupon set in {cal_path} ({state})",
                            MappingProxyType(dict(latest.measurements)))
    else:
        state = "all measured before; measuring again makes a new session"
    return RecordTarget(latest.coupon_set, f"the latest {kind} coupon set in {cal_path} ({state})")


@dataclass(frozen=True)
class Recorded:
    path: Path
    session_number: int  # 1-based, as `calibrate show` numbers them
    added_to_existing: bool


def record_measurements(profile, kind: str, measurements: dict[str, Measurement], *, coupon_set: CouponSet,
                        path=None, material=None, now: dt.datetime | None = None) -> Recorded:
    """Store measurements of ``coupon_set``; nothing already stored is ever replaced.

    They complete the latest session of that set when it lacks exactly those coupons
    (coupons just made, or a measurement stopped half-way); otherwise -- measuring coupons
    again -- they start a new session, and the fits follow the newest session.
    """
    if not measurements:
        raise UserError("no measurements given; nothing stored")
    cal_path, cal = _open_for_update(profile, material, path)
    sessions = list(cal.sessions)
    latest = next((i for i in range(len(sessions) - 1, -1, -1) if sessions[i].kind == kind), None)
    stamp = now or _now()
    try:
        if (latest is not None and sessions[latest].coupon_set == coupon_set
                and not set(sessions[latest].measurements) & set(measurements)):
            old = sessions[latest]
            merged = {**old.measurements, **measurements}
            sessions[latest] = Session.model_validate({**old.model_dump(), "measurements": merged,
                                                       "measured": stamp})
            index, added = latest, True
        else:
            sessions.append(Session(kind=kind, coupon_set=coupon_set, measurements=dict(measurements),
                                    measured=stamp))
            index, added = len(sessions) - 1, False
    except ValidationError as exc:
        raise UserError(f"measurements: {_describe(exc)}; nothing stored") from None
    saved = save_calibration(cal_path, cal.model_copy(update={"sessions": sessions}))
    return Recorded(saved, index + 1, added)


# -- one print for several layer heights ---------------------------------------------------
#
# A Pattern has one layer height, but a user wants the whole shrinkage set in one print.
# Each layer height's coupons are planned on their own and the layers are merged by
# height: at every z the nozzle prints whatever layers of any group end there, lowest
# first, so it never moves below a top it has already printed. Two groups' layers that end
# at the same z stay separate Layers (each with its own height, which the extrusion uses).


def coupon_toolpaths(patterns: list[Pattern], profile) -> Toolpaths:
    """Plan each coupon Pattern and stack all their layers by z (pattern frame)."""
    from .toolpath import plan_toolpaths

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
    from .gcode import part_extent, place_on_bed, write_gcode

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


# -- the report ----------------------------------------------------------------------------


def measurement_text(coupon: Coupon, m: Measurement) -> str:
    """One stored measurement as typed, and what it means (alpha, or bend and theta)."""
    if coupon.kind == "shrinkage":
        return f"{m.final_length_mm:g} mm -> alpha {alpha_of(coupon, m.final_length_mm):.3f}"
    given = f"{m.angle_deg:g} deg" if m.angle_deg is not None else f"chord {m.chord_mm:g}, height {m.height_mm:g} mm"
    return f"{given} -> {bend_angle_deg(m):.1f} deg, theta {theta_of(coupon, m):.5f} rad/mm"


def sessions_text(cal: CalibrationFile) -> list[str]:
    lines = []
    for index, s in enumerate(cal.sessions):
        printed = s.printed.isoformat() if s.printed else "-"
        measured = s.measured.isoformat() if s.measured else "not yet measured"
        lines.append(f"session {index + 1}: {s.kind}, coupons made {printed}, measured {measured}, "
                     f"{len(s.measurements)}/{len(s.coupon_set.coupons)} coupons")
        for coupon in s.coupon_set.ordered():
            if coupon.id in s.measurements:
                lines.append(f"  {coupon.describe()}: {measurement_text(coupon, s.measurements[coupon.id])}")
    return lines


def fit_text(fit: CurveFit, unit: str, scale: float = 1.0) -> list[str]:
    lines = [f"  fit: {fit.quality(scale, unit)}"]
    for p in fit.points:
        spread = f" +- {p.std * scale:.4g} (n={p.n})" if p.n else ""
        lines.append(f"    {x_label(fit.x_name, p.x):>20s}: mean {p.mean * scale:.4g}{spread}, "
                     f"fitted {p.fitted * scale:.4g} +- {p.sigma * scale:.2g}{' ' + unit if unit else ''}")
    lines += [f"  WARNING: {w}" for w in fit.warnings]
    return lines


def calibration_report(profile, *, path=None, material=None) -> str:
    """What `calibrate show` prints: sessions, fits with their quality, the parameters in use."""
    cal_path, cal = _read_if_any(profile, material, path)
    lines = [f"calibration file: {cal_path}" + ("" if cal else " (none yet)")]
    if cal:
        lines += sessions_text(cal)
    shrink = shrinkage_fit(cal, path=cal_path)
    lines.append("shrinkage ratio alpha vs layer thickness" + ("" if shrink else " (documented defaults)"))
    lines += fit_text(shrink or default_shrinkage_fit(), "")
    bend = bending_fit(cal, path=cal_path)
    lines.append("bending theta vs actuator layers" + (f" at {bend[1]:g} mm layers" if bend else " (documented defaults)"))
    lines += fit_text(bend[0] if bend else default_bending_fit(), "deg/mm", math.degrees(1))
    choice = shrinkage_choice(profile, path=path, material=material)
    curve = bending_curve(profile, path=path, material=material)
    lines.append(f"shrinkage method uses: {choice.layer_height_mm:g} mm layers, alpha {choice.alpha:.3f}"
                 f" +- {choice.alpha_sigma:.3f} [{choice.source}]")
    pts = ", ".join(f"{k}: {math.degrees(t):.3f}" for k, t in curve.points)
    lines.append(f"bending method uses: {curve.layer_height_mm:g} mm layers, deg/mm by actuator layers {pts}; "
                 f"it picks the fewest layers that reach the mesh's largest bend [{curve.source}]")
    return "\n".join(lines)


def plot_calibration(png_path, profile, *, path=None, material=None) -> Path:
    """Both curves as the paper's Figures 5 and 13: points with their spread, the fit, its band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cal_path, cal = _read_if_any(profile, material, path)
    shrink = shrinkage_fit(cal, path=cal_path) or default_shrinkage_fit()
    bend = bending_fit(cal, path=cal_path)
    bend_fit = bend[0] if bend else default_bending_fit()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=100)
    _plot_fit(axes[0], shrink, 1.0, "actuator layer thickness (mm)", "shrinkage ratio (final / initial)",
              "shrinkage vs layer thickness (cf. paper Fig. 5)")
    _plot_fit(axes[1], bend_fit, math.degrees(1), "actuator layers", "bending (deg / mm)",
              "bending vs actuator layers (cf. paper Fig. 13)")
    fig.suptitle(f"{profile.name}, {cal.material if cal else material_key(profile, material)}")
    fig.tight_layout()
    png_path = Path(png_path)
    with atomic_writer(png_path, "wb") as fh:
        fig.savefig(fh, format="png")
    plt.close(fig)
    return png_path


def _plot_fit(ax, fit: CurveFit, scale: float, xlabel: str, ylabel: str, title: str) -> None:
    xs = np.array([p.x for p in fit.points])
    measured = any(p.n for p in fit.points)
    ax.errorbar(xs, [p.mean * scale for p in fit.points], yerr=[p.std * scale for p in fit.points],
                fmt="o", capsize=3, label="measured (mean, spread)" if measured else "documented default")
    if len(xs) > 1:
        grid = np.linspace(xs[0], xs[-1], 100)
        ys = np.array([fit.value(x) for x in grid]) * scale
        band = np.array([fit.sigma_at(x) for x in grid]) * scale
        ax.plot(grid, ys, "-", label="monotone fit")
        ax.fill_between(grid, ys - band, ys + band, alpha=0.25, label="fit uncertainty")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.set_title(title + ("" if measured else "\nuncalibrated: documented defaults"), fontsize=10)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
