"""Printer profiles: load, inherit, validate.

A profile is a YAML file. ``inherits: NAME`` takes another profile as the base and the
file's own fields override it (mappings are merged key by key, everything else replaced).
Every field is validated where it is read; a bad one is refused with one line naming the
file, the field and the problem (:class:`~fourdmesh.errors.ProfileError`).

Profiles are found, in order, at an explicit path, in the user folder
(``fsutil.config_dir() / "profiles"``) and among the profiles shipped with fourdmesh.
"""

from __future__ import annotations

import string
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from .errors import ProfileError
from .fsutil import config_dir

# Keys a G-code template may use. Templates are filled with str.format_map from exactly
# these values -- never eval'd (FullControl's eval() in templates is what we avoid).
TEMPLATE_KEYS = frozenset(
    {
        "hotend_c",
        "bed_c",
        "standby_c",
        "fan_percent",
        "fan_pwm",
        "park_x_mm",
        "park_y_mm",
        "z_lift_mm",
        "retract_mm",
        "retract_feed_mm_min",
        "travel_feed_mm_min",
        "max_x_mm",
        "max_y_mm",
        "max_z_mm",
        "z_mm",
        "x_mm",
        "y_mm",
        "e_mm",
        "feed_mm_min",
    }
)

# libyaml's loader when PyYAML was built with it (the wheels are): the same documents, ~6x faster.
_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, strict=False)


class Connection(_Strict):
    baud: int = Field(250000, gt=0)
    rx_buffer_bytes: int = Field(128, ge=32, description="firmware serial RX buffer (Marlin RX_BUFFER_SIZE)")
    command_buffer: int = Field(4, ge=1, description="firmware command queue length (Marlin BUFSIZE)")
    connect_timeout_s: float = Field(10.0, gt=0)
    ok_timeout_s: float = Field(5.0, gt=0, description="no reply for this long: poke with M105")
    busy_timeout_s: float = Field(120.0, gt=0, description="blocking command (M109, G28) may take this long")
    reset_on_open: bool = Field(True, description="opening the port resets the board (DTR)")
    max_line_chars: int = Field(95, ge=20, description="longest line the firmware reads whole, N and checksum "
                                "included (Marlin: MAX_CMD_SIZE - 1)")


class Volume(_Strict):
    x_mm: float = Field(gt=0)
    y_mm: float = Field(gt=0)
    z_mm: float = Field(gt=0)


class AxisLimits(_Strict):
    x: float = Field(gt=0)
    y: float = Field(gt=0)
    z: float = Field(gt=0)
    e: float = Field(gt=0)


class Motion(_Strict):
    max_feedrate_mm_s: AxisLimits
    max_accel_mm_s2: AxisLimits
    print_accel_mm_s2: float = Field(gt=0, description="M204 P")
    travel_accel_mm_s2: float = Field(gt=0, description="M204 T")
    junction_deviation_mm: float | None = Field(0.05, gt=0)
    jerk_mm_s: AxisLimits | None = None
    min_segment_time_us: float = Field(20000, ge=0)
    planner_moves: int = Field(16, ge=1, description="firmware planner buffer (BLOCK_BUFFER_SIZE)")

    @model_validator(mode="after")
    def _one_corner_model(self) -> "Motion":
        if self.junction_deviation_mm is None and self.jerk_mm_s is None:
            raise ValueError("give junction_deviation_mm or jerk_mm_s (the time estimator needs one)")
        return self


class Process(_Strict):
    layer_height_mm: float = Field(gt=0)
    first_layer_height_mm: float | None = Field(None, gt=0)
    line_width_mm: float = Field(gt=0)
    print_feed_mm_min: float = Field(gt=0)
    first_layer_feed_mm_min: float | None = Field(None, gt=0)
    travel_feed_mm_min: float = Field(gt=0)
    z_feed_mm_min: float = Field(600, gt=0)
    retract_mm: float = Field(ge=0)
    retract_feed_mm_min: float = Field(gt=0)
    retract_min_travel_mm: float = Field(2.0, ge=0, description="travels shorter than this do not retract")
    z_hop_mm: float = Field(0.0, ge=0)
    block_overlap_mm: float = Field(ge=0, description="adjacent blocks overlap by this so they fuse")
    joint_density: float = Field(0.5, gt=0, le=1, description="infill of joints and porous blocks")
    # The solid block of cross lines at each beam end, between the joint and the actuator.
    # Unset: one line width (the least that prints as a block); 0: the actuator meets the
    # joint directly, fused to it by block_overlap_mm.
    passive_end_mm: float | None = Field(None, ge=0, le=50, description="passive block at each beam end")
    extrusion_multiplier: float = Field(1.0, gt=0, le=3)
    fan_percent: float = Field(100, ge=0, le=100)


class Material(_Strict):
    name: str = "PLA"
    density_g_cm3: float = Field(1.24, gt=0)
    glass_transition_c: float = Field(65, gt=0)
    # The bending method's reach: the paper's largest principal curvature for PLA (0.022/mm).
    max_bending_curvature_per_mm: float = Field(0.022, gt=0, lt=1)
    # The printed beams' elasticity and strength, for the morph prediction and the load test
    # (fourdmesh simulate). The paper's space-frame FEA used PLA's E = 3.5 GPa and nu = 0.36.
    youngs_modulus_mpa: float = Field(3500, gt=0, le=500_000, description="Young's modulus E of the printed beams")
    poisson_ratio: float = Field(0.36, ge=0, lt=0.5)
    tensile_strength_mpa: float = Field(50, gt=0, le=5_000, description="the load test's safety factor is against this")


class Temperatures(_Strict):
    hotend_c: float = Field(ge=0)
    bed_c: float = Field(ge=0)
    standby_c: float | None = Field(None, ge=0, description="hotend while paused; null keeps hotend_c")
    hotend_max_c: float = Field(gt=0)
    bed_max_c: float = Field(gt=0)

    @model_validator(mode="after")
    def _below_limits(self) -> "Temperatures":
        if self.hotend_c > self.hotend_max_c:
            raise ValueError(f"hotend_c {self.hotend_c:g} is above hotend_max_c {self.hotend_max_c:g}")
        if self.standby_c is not None and self.standby_c > self.hotend_max_c:
            raise ValueError(f"standby_c {self.standby_c:g} is above hotend_max_c {self.hotend_max_c:g}")
        if self.bed_c > self.bed_max_c:
            raise ValueError(f"bed_c {self.bed_c:g} is above bed_max_c {self.bed_max_c:g}")
        return self


class Templates(_Strict):
    start: str = ""
    end: str = ""
    pause: str = ""
    resume: str = ""
    cancel: str = ""

    @model_validator(mode="after")
    def _known_keys(self) -> "Templates":
        for name in ("start", "end", "pause", "resume", "cancel"):
            text = getattr(self, name)
            try:
                fields = [f for _, f, _, _ in string.Formatter().parse(text) if f is not None]
            except ValueError as exc:
                raise ValueError(f"{name}: bad template ({exc}); write literal braces as {{{{ }}}}") from None
            for field in fields:
                if field not in TEMPLATE_KEYS:
                    raise ValueError(
                        f"{name}: unknown key {{{field}}}; allowed: {', '.join(sorted(TEMPLATE_KEYS))}"
                    )
        return self


class Trigger(_Strict):
    """The triggering recipe (paper, "Triggering method"): hot water above PLA's Tg."""

    water_temp_c: float = Field(79.4, gt=0, lt=100)
    time_min: float = Field(2.5, gt=0)
    resolidify_temp_c: float = Field(60.0, gt=0, lt=100)
    sugar_density_g_cm3: float | None = Field(None, gt=1.0, lt=2.0)


class PrinterProfile(_Strict):
    name: str = Field(min_length=1)
    inherits: str | None = None
    firmware: Literal["marlin", "reprap"] = "marlin"
    connection: Connection = Connection()
    build_volume: Volume
    bed_margin_mm: float = Field(5.0, ge=0)
    nozzle_diameter_mm: float = Field(gt=0)
    filament_diameter_mm: float = Field(gt=0)
    motion: Motion
    process: Process
    material: Material = Material()
    temperatures: Temperatures
    gcode: Templates = Templates()
    trigger: Trigger = Trigger()
    park_x_mm: float = Field(0.0, ge=0)
    park_y_mm: float = Field(0.0, ge=0)
    pause_z_lift_mm: float = Field(10.0, ge=0)
    # Where the profile came from, for messages (not a YAML field).
    source: str = Field("", exclude=True)

    @model_validator(mode="after")
    def _consistent(self) -> "PrinterProfile":
        v = self.build_volume
        if 2 * self.bed_margin_mm >= min(v.x_mm, v.y_mm):
            raise ValueError("bed_margin_mm leaves no printable area")
        if self.park_x_mm > v.x_mm or self.park_y_mm > v.y_mm:
            raise ValueError("park position is outside the build volume")
        if self.process.line_width_mm < self.nozzle_diameter_mm * 0.5:
            raise ValueError("process.line_width_mm is under half the nozzle diameter")
        if self.process.layer_height_mm > self.nozzle_diameter_mm:
            raise ValueError("process.layer_height_mm is thicker than the nozzle diameter")
        return self

    # -- derived values ----------------------------------------------------------
    @property
    def printable_xy_mm(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of the bed inside the margin."""
        m = self.bed_margin_mm
        return (m, m, self.build_volume.x_mm - m, self.build_volume.y_mm - m)

    def template_values(self, **extra: float) -> dict[str, float]:
        t = self.temperatures
        values: dict[str, float] = {
            "hotend_c": t.hotend_c,
            "bed_c": t.bed_c,
            "standby_c": t.standby_c if t.standby_c is not None else t.hotend_c,
            "fan_percent": self.process.fan_percent,
            "fan_pwm": round(self.process.fan_percent * 255 / 100),
            "park_x_mm": self.park_x_mm,
            "park_y_mm": self.park_y_mm,
            "z_lift_mm": self.pause_z_lift_mm,
            "retract_mm": self.process.retract_mm,
            "retract_feed_mm_min": self.process.retract_feed_mm_min,
            "travel_feed_mm_min": self.process.travel_feed_mm_min,
            "max_x_mm": self.build_volume.x_mm,
            "max_y_mm": self.build_volume.y_mm,
            "max_z_mm": self.build_volume.z_mm,
            "z_mm": 0.0,
            "x_mm": 0.0,
            "y_mm": 0.0,
            "e_mm": 0.0,
            "feed_mm_min": self.process.print_feed_mm_min,
        }
        for key, value in extra.items():
            if key not in TEMPLATE_KEYS:
                raise KeyError(f"not a template key: {key}")
            values[key] = value
        return values

    def render(self, template: str, **extra: float) -> list[str]:
        """Fill one of the profile's G-code templates; returns its non-empty lines."""
        text = getattr(self.gcode, template)
        values = {k: _fmt(v) for k, v in self.template_values(**extra).items()}
        filled = text.format_map(values)
        return [line.strip() for line in filled.splitlines() if line.strip()]


def _fmt(value: float) -> str:
    return f"{value:.3f}".rstrip("0").rstrip(".") if isinstance(value, float) else str(value)


# -- loading ---------------------------------------------------------------------

def shipped_dir() -> Path:
    return Path(str(resources.files("fourdmesh.printer_profiles")))


def user_dir() -> Path:
    return config_dir() / "profiles"


def available_profiles() -> dict[str, Path]:
    """Profile name -> file; user profiles shadow shipped ones of the same name."""
    found: dict[str, Path] = {}
    for folder in (shipped_dir(), user_dir()):
        if folder.is_dir():
            for path in sorted(folder.glob("*.yaml")):
                found[path.stem] = path
    return found


def _locate(name_or_path: str | Path) -> Path:
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.parent != Path("."):
        if p.is_dir():
            raise ProfileError(f"{p}: is a folder, not a profile; give a .yaml file or a profile name "
                               "(`fourdmesh profiles` lists them)")
        if not p.is_file():
            raise ProfileError(f"{p}: no such profile file")
        return p
    profiles = available_profiles()
    if str(name_or_path) not in profiles:
        raise ProfileError(
            f"unknown profile '{name_or_path}'; known: {', '.join(sorted(profiles)) or 'none'} "
            f"(or give a path to a .yaml file)"
        )
    return profiles[str(name_or_path)]


def _read_yaml(path: Path) -> dict[str, Any]:
    try:
        data = yaml.load(path.read_text(encoding="utf-8"), Loader=_SAFE_LOADER)
    except UnicodeDecodeError:
        raise ProfileError(f"{path}: not a text file; a profile is YAML") from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise ProfileError(f"{path}: YAML syntax error{where}: {problem}") from None
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read ({exc.strerror})") from None
    if data is None:
        raise ProfileError(f"{path}: the file is empty; a profile needs at least name and inherits")
    if not isinstance(data, dict):
        raise ProfileError(f"{path}: a profile is a YAML mapping of fields, not {type(data).__name__}")
    return data


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in over.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def _resolve(path: Path, seen: tuple[Path, ...]) -> dict[str, Any]:
    if path.resolve() in seen:
        chain = " -> ".join(p.stem for p in seen + (path,))
        raise ProfileError(f"{path}: inherits: forms a loop ({chain})")
    data = _read_yaml(path)
    parent = data.get("inherits")
    if parent is None:
        return data
    if not isinstance(parent, str):
        raise ProfileError(f"{path}: field 'inherits': must be a profile name")
    sibling = path.parent / f"{parent}.yaml"
    try:
        parent_path = sibling if sibling.is_file() else _locate(parent)
    except ProfileError as exc:
        raise ProfileError(f"{path}: field 'inherits': {exc}") from None
    base = _resolve(parent_path, seen + (path.resolve(),))
    base.pop("name", None)
    return _merge(base, data)


def _describe(exc: ValidationError) -> str:
    err = exc.errors()[0]
    field = ".".join(str(p) for p in err["loc"])
    msg = err["msg"]
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, "):]
    elif err["type"] == "extra_forbidden":
        msg = "unknown field (check the spelling; see `fourdmesh profiles show generic_marlin`)"
    elif err["type"] == "missing":
        msg = "required field is missing"
    elif not isinstance(err.get("input"), dict):
        msg = f"{msg} (got {err.get('input')!r})"
    more = f" (and {len(exc.errors()) - 1} more problems)" if len(exc.errors()) > 1 else ""
    return (f"field '{field}': {msg}" if field else msg) + more


def load_profile(name_or_path: str | Path = "stacker_s4") -> PrinterProfile:
    """Load a profile by name (user folder, then shipped) or by path, inheritance resolved."""
    path = _locate(name_or_path)
    data = _resolve(path, ())
    try:
        return PrinterProfile.model_validate({**data, "source": str(path)})
    except ValidationError as exc:
        raise ProfileError(f"{path}: {_describe(exc)}") from None


def profile_to_yaml(profile: PrinterProfile) -> str:
    """The resolved profile as YAML (what `fourdmesh profiles show` prints)."""
    data = profile.model_dump(mode="json", exclude={"source"})
    data.pop("inherits", None)
    return yaml.safe_dump(data, sort_keys=False, width=100)
