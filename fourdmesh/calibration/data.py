"""The calibration file: its data model, the checks every measurement passes, where it lives.

One YAML file per printer and material (``fsutil.data_dir() / "calibration"``) holds every
session: the coupon set that was printed, when, and what was measured on it. A value that no
coupon could have (longer than printed, an impossible angle) is refused both when typed and
when the file is read back. :mod:`fourdmesh.calibration` is the entry point and re-exports this.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ..errors import ProfileError, UserError
from ..fsutil import atomic_writer, data_dir

# libyaml's loader when PyYAML was built with it (the wheels are): the same documents, ~6x faster.
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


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


Status = Literal["open", "complete"]


class Session(_Strict):
    """One coupon set and what was measured on it.

    ``open`` while some coupon is neither measured nor skipped (values are stored one by one as
    they are typed, so a session stopped half-way is in the file as such); ``complete`` once
    every coupon is measured or skipped (lost, broken). The status follows from the coupons;
    it is written out so that the file says it, and checked when read.
    """

    kind: Kind
    status: Status = "open"
    printed: dt.datetime | None = Field(None, description="when the coupon G-code was made")
    measured: dt.datetime | None = Field(None, description="when the latest measurement was stored")
    coupon_set: CouponSet
    measurements: dict[str, Measurement] = {}
    skipped: list[str] = Field([], description="coupons passed over when asked (lost or broken)")
    note: str = ""

    @model_validator(mode="before")
    @classmethod
    def _status_of_format_1(cls, data):
        # Format 1 had no status: a session holding every coupon was finished; one stopped
        # half-way (with q) was continued by `record`, i.e. open.
        if isinstance(data, dict) and "status" not in data:
            coupons = data.get("coupon_set")
            coupons = coupons.coupons if isinstance(coupons, CouponSet) else (coupons or {}).get("coupons", {})
            done = set(data.get("measurements") or {}) | set(data.get("skipped") or [])
            data = {**data, "status": "complete" if coupons and set(coupons) <= done else "open"}
        return data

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
        for cid in self.skipped:
            if cid not in self.coupon_set.coupons or cid in self.measurements:
                raise ValueError(f"skipped: {cid} is " + ("measured" if cid in self.measurements
                                                          else "no coupon of coupon_set"))
        if self.status != self.status_due:
            missing = id_list(c.id for c in self.missing())
            raise ValueError(f"status: {self.status}, but " + (f"{missing} neither measured nor skipped"
                             if missing else "every coupon is measured or skipped (complete)"))
        return self

    def missing(self) -> list["Coupon"]:
        """The coupons still to measure, in order."""
        return [c for c in self.coupon_set.ordered() if c.id not in self.measurements and c.id not in self.skipped]

    @property
    def status_due(self) -> str:
        return "open" if self.missing() else "complete"


class CalibrationFile(_Strict):
    # Format 2 added a session's status and skipped coupons; format 1 files read as before.
    format: Literal[1, 2] = 2
    profile: str = Field(min_length=1)
    material: str = Field(min_length=1)
    sessions: list[Session] = []


def _id_range(coupons: dict) -> str:
    numbers = sorted(spec.number for spec in coupons.values())
    return f"C{numbers[0]}..C{numbers[-1]}" if len(numbers) > 1 else f"C{numbers[0]}"


def id_list(ids: Iterable[str]) -> str:
    """``C1, C2, C5..C9`` (runs of three or more consecutive coupons shortened), or ``none``."""
    ids = list(ids)
    parts, i = [], 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and _num(ids[j + 1]) is not None and _num(ids[j + 1]) == (_num(ids[j]) or 0) + 1:
            j += 1
        parts.append(f"{ids[i]}..{ids[j]}" if j - i >= 2 else ", ".join(ids[i:j + 1]))
        i = j + 1
    return ", ".join(parts) or "none"


def _num(cid: str) -> int | None:
    return int(cid[1:]) if re.fullmatch(r"C\d+", cid) else None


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


def describe_validation_error(exc: ValidationError) -> str:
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
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_SAFE_LOADER)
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
        raise ProfileError(f"{path}: {describe_validation_error(exc)}; fix or remove the file") from None


def calibration_to_yaml(cal: CalibrationFile) -> str:
    data = {**cal.model_dump(mode="json", exclude_none=True), "format": 2}  # a format 1 file read is saved as 2
    head = (f"# fourdmesh calibration of {cal.profile} with {cal.material}: every measurement session,\n"
            f"# oldest first. Written by `fourdmesh calibrate`; `fourdmesh calibrate show` reads it.\n")
    # Flow style for the leaves: one line per coupon and per measurement.
    return head + yaml.safe_dump(data, sort_keys=False, width=200, default_flow_style=None)


def save_calibration(path, cal: CalibrationFile) -> Path:
    path = Path(path)
    with atomic_writer(path) as fh:
        fh.write(calibration_to_yaml(cal))
    return path


def open_for_update(profile, material, path) -> tuple[Path, CalibrationFile]:
    cal_path = calibration_path(profile, material=material, path=path)
    if cal_path.exists():
        cal = load_calibration(cal_path)
        _check_owner(cal_path, cal, profile, material)
    else:
        cal = CalibrationFile(profile=profile_stem(profile), material=material_key(profile, material))
    return cal_path, cal


def calibration_in_force(profile, material, path) -> tuple[Path, CalibrationFile | None]:
    """The calibration in force; None when there is none. An explicit path must exist."""
    cal_path = calibration_path(profile, material=material, path=path)
    if not cal_path.exists() and not _explicit(path):
        return cal_path, None
    cal = load_calibration(cal_path)
    _check_owner(cal_path, cal, profile, material)
    return cal_path, cal


def _check_owner(cal_path: Path, cal: CalibrationFile, profile, material) -> None:
    want = (profile_stem(profile), material_key(profile, material if material is not None else cal.material))
    if (cal.profile, cal.material) != want:
        raise ProfileError(f"{cal_path}: it calibrates {cal.profile} with {cal.material}, not "
                           f"{want[0]} with {want[1]}; pick the right --calibration file or --profile")


def utc_now() -> dt.datetime:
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
