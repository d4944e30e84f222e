"""Typing measurements in and storing them: each accepted value is in the file at once.

A value typed at the prompt or in the calibration screen is parsed and checked here
(:func:`parse_measurement`, the same for both), then stored by a :class:`Recorder` in its own
atomic rewrite of the calibration file before the next one is asked for. Ctrl-D, Ctrl-C, a
closed terminal or a killed process therefore lose at most the value being typed; the session
stays ``open`` in the file and `calibrate record` continues it (:func:`record_target`).

Two recorders on one file (two terminals, or the prompt and a TUI) each re-read the file under
an exclusive lock before every write, so they merge into the same open session; a coupon one
of them stored is refused by the other ("already stored"), never overwritten.
:mod:`fourdmesh.calibration` is the entry point and re-exports this.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Iterable, Iterator, Mapping

from pydantic import ValidationError

from .coupons import bending_coupons, shrinkage_coupons
from .data import (
    KINDS, Coupon, CouponSet, Measurement, Session, describe_validation_error, utc_now, open_for_update,
    bend_angle_deg, calibration_path, check_measurement, id_list, load_calibration, save_calibration,
)
from ..errors import UserError


# -- a typed value -----------------------------------------------------------------------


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


# -- where a session stands ----------------------------------------------------------------


def session_state(session: Session, number: int) -> str:
    """One line: the session's status, what it holds, what it still lacks."""
    held = f"{len(session.measurements)} of {len(session.coupon_set.coupons)} coupons measured"
    if session.skipped:
        held += f", {len(session.skipped)} skipped ({id_list(session.skipped)})"
    if session.status == "complete":
        return f"session {number} is complete: {held}"
    return f"session {number} is open: {held}; still missing {id_list(c.id for c in session.missing())}"


@dataclass(frozen=True)
class RecordTarget:
    """What `calibrate record` measures: a coupon set, and what of it is already stored."""

    coupon_set: CouponSet
    description: str
    # What an open session already holds: kept as stored, not asked again, but part of the
    # curve a screen draws while the rest is typed.
    stored: Mapping[str, Measurement] = field(default_factory=dict)
    skipped: frozenset[str] = frozenset()
    session_number: int | None = None  # the open session continued; None: a new one at the first value

    @property
    def measured(self) -> frozenset[str]:
        return frozenset(self.stored)

    def to_ask(self) -> list[Coupon]:
        return [c for c in self.coupon_set.ordered() if c.id not in self.measured and c.id not in self.skipped]

    def refuse_stored(self, coupon_ids: Iterable[str]) -> None:
        """A value for a coupon this session already holds is refused, not turned into a new session.

        Storing it would start a session of just the re-typed coupons: one corrected value
        would sit alone in the newest session.
        """
        again = [cid for cid in coupon_ids if cid in self.stored or cid in self.skipped]
        if again:
            cid = again[0]
            held = ("skipped as lost or broken" if cid in self.skipped else
                    measurement_text(self.coupon_set.coupon(cid), self.stored[cid]).split(" -> ")[0])
            left = id_list(c.id for c in self.to_ask())
            raise UserError(f"{cid}: already stored in this session ({held}); values are never replaced. "
                            f"Give only the coupons not yet measured ({left}), or print a new coupon set "
                            f"to measure again; nothing stored")


def measurement_text(coupon: Coupon, m: Measurement) -> str:
    """One stored measurement as typed, and what it means (alpha, or bend and theta)."""
    from .data import alpha_of, theta_of

    if coupon.kind == "shrinkage":
        return f"{m.final_length_mm:g} mm -> alpha {alpha_of(coupon, m.final_length_mm):.3f}"
    given = f"{m.angle_deg:g} deg" if m.angle_deg is not None else f"chord {m.chord_mm:g}, height {m.height_mm:g} mm"
    return f"{given} -> {bend_angle_deg(m):.1f} deg, theta {theta_of(coupon, m):.5f} rad/mm"


def record_target(profile, kind: str, *, path=None, material=None) -> RecordTarget:
    """The latest coupon set of ``kind``: its open session continued, or measured anew.

    No coupon set made yet (by `calibrate shrinkage|bending`): the default set. The latest
    session complete: the same set, measured again into a new session at the first value.
    """
    if kind not in KINDS:
        raise UserError(f"calibrate record: {kind!r} is not one of {', '.join(KINDS)}")
    cal_path = calibration_path(profile, material=material, path=path)
    cal = load_calibration(cal_path) if cal_path.exists() else None
    numbered = [(i + 1, s) for i, s in enumerate(cal.sessions if cal else []) if s.kind == kind]
    if not numbered:
        make = shrinkage_coupons if kind == "shrinkage" else bending_coupons
        return RecordTarget(make(profile)[1], f"the default {kind} coupon set (none made yet in {cal_path})")
    number, latest = numbered[-1]
    where = f"the latest {kind} coupon set in {cal_path}"
    if latest.status == "complete":
        return RecordTarget(latest.coupon_set, f"{where} ({session_state(latest, number)}; measuring "
                                               f"again makes a new session)")
    if not latest.measurements and not latest.skipped:
        state = f"session {number}: printed, not yet measured"
    else:
        state = f"{session_state(latest, number)}; asking for the rest"
    return RecordTarget(latest.coupon_set, f"{where} ({state})", MappingProxyType(dict(latest.measurements)),
                        frozenset(latest.skipped), number)


# -- storing -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Recorded:
    path: Path
    session_number: int  # 1-based, as `calibrate show` numbers them
    added_to_existing: bool
    session: Session | None = None  # the session as stored


@contextlib.contextmanager
def _locked(cal_path: Path) -> Iterator[None]:
    """An exclusive lock for one read-modify-write of a calibration file (held milliseconds).

    The lock is on the file's folder: the file itself is replaced by every write, so a lock
    on it would be on a file no longer there; a lock file would be litter beside it.
    """
    cal_path.parent.mkdir(parents=True, exist_ok=True)
    try:
        import fcntl
    except ImportError:  # not POSIX: no second writer is guarded against
        yield
        return
    fd = os.open(cal_path.parent, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def _session_to_join(sessions: list[Session], kind: str, coupon_set: CouponSet, number: int | None,
                     keys: set[str], cal_path: Path) -> int | None:
    """Index of the session these values go into; None for a new one."""
    if number is None:
        latest = next((i for i in range(len(sessions) - 1, -1, -1) if sessions[i].kind == kind), None)
        if latest is None:
            return None
        s = sessions[latest]
        held = set(s.measurements) | set(s.skipped)
        return latest if s.status == "open" and s.coupon_set == coupon_set and not keys & held else None
    if not 1 <= number <= len(sessions) or sessions[number - 1].kind != kind \
            or sessions[number - 1].coupon_set != coupon_set:
        raise UserError(f"{cal_path}: session {number} is no longer this {kind} coupon set (the file was "
                        f"changed meanwhile); run `fourdmesh calibrate record {kind}` again; nothing stored")
    s = sessions[number - 1]
    again = sorted(keys & (set(s.measurements) | set(s.skipped)))
    if again:
        raise UserError(f"{again[0]}: already stored in session {number} of {cal_path} (by another "
                        f"recording meanwhile?); values are never replaced; not stored")
    if s.status == "complete":
        raise UserError(f"{cal_path}: session {number} is already complete; not stored")
    return number - 1


def store_values(profile, kind: str, coupon_set: CouponSet, measurements: Mapping[str, Measurement],
                 skipped: Iterable[str] = (), *, number: int | None = None, path=None, material=None,
                 now: dt.datetime | None = None) -> Recorded:
    """Store checked values (and coupons passed over) in one atomic rewrite of the calibration file.

    ``number``: the session to add to (it must still be open and lack these coupons). Without
    it, the latest session joins when it is an open session of the same set lacking them;
    otherwise a new session is appended (measuring again never replaces a value).
    """
    skipped = list(skipped)
    cal_path = calibration_path(profile, material=material, path=path)
    with _locked(cal_path):
        cal_path, cal = open_for_update(profile, material, path)
        sessions = list(cal.sessions)
        index = _session_to_join(sessions, kind, coupon_set, number, set(measurements) | set(skipped), cal_path)
        fields = {"measured": now or utc_now()} if measurements else {}
        try:
            if index is None:
                # No status given: the model sets it from the coupons measured or skipped.
                sessions.append(Session.model_validate({"kind": kind, "coupon_set": coupon_set, **fields,
                                                        "measurements": dict(measurements), "skipped": skipped}))
                index, added = len(sessions) - 1, False
            else:
                old = sessions[index].model_dump(exclude={"status"})
                sessions[index] = Session.model_validate({
                    **old, **fields, "coupon_set": sessions[index].coupon_set,
                    "measurements": {**sessions[index].measurements, **measurements},
                    "skipped": [*sessions[index].skipped, *skipped]})
                added = True
        except ValidationError as exc:
            raise UserError(f"measurements: {describe_validation_error(exc)}; nothing stored") from None
        saved = save_calibration(cal_path, cal.model_copy(update={"sessions": sessions}))
    return Recorded(saved, index + 1, added, sessions[index])


def record_measurements(profile, kind: str, measurements: dict[str, Measurement], *, coupon_set: CouponSet,
                        path=None, material=None, now: dt.datetime | None = None) -> Recorded:
    """Store measurements of ``coupon_set`` at once; nothing already stored is ever replaced.

    They complete the latest session of that set when it is open and lacks exactly those
    coupons (coupons just made, or a measurement stopped half-way); otherwise -- measuring
    coupons again -- they start a new session.
    """
    if not measurements:
        raise UserError("no measurements given; nothing stored")
    return store_values(profile, kind, coupon_set, measurements, path=path, material=material, now=now)


def add_coupon_session(profile, coupon_set: CouponSet, *, path=None, material=None,
                       now: dt.datetime | None = None) -> Path:
    """Remember a coupon set that was just made, so `record` knows what it measures."""
    cal_path = calibration_path(profile, material=material, path=path)
    with _locked(cal_path):
        cal_path, cal = open_for_update(profile, material, path)
        session = Session(kind=coupon_set.kind, printed=now or utc_now(), coupon_set=coupon_set)
        return save_calibration(cal_path, cal.model_copy(update={"sessions": [*cal.sessions, session]}))


@dataclass
class Recorder:
    """One recording: each value stored on its own, at once, before the next one is asked for.

    The prompt of `calibrate record` and the calibration screen both store through this. The
    first value pins the session (the target's open one, else a new one); every later value
    goes into that session or is refused.
    """

    profile: object
    kind: str
    coupon_set: CouponSet
    path: object = None
    material: str | None = None
    session_number: int | None = None
    measured: list[str] = field(default_factory=list)  # what this recording stored
    skipped: list[str] = field(default_factory=list)
    last: Recorded | None = None
    joined: bool = False

    @property
    def recorded(self) -> Recorded | None:
        """What this recording did, as one store of everything would have reported it."""
        if self.last is None:
            return None
        return Recorded(self.last.path, self.last.session_number, self.joined, self.last.session)

    @classmethod
    def for_target(cls, profile, kind: str, target: RecordTarget, *, path=None, material=None) -> "Recorder":
        return cls(profile, kind, target.coupon_set, path, material, target.session_number)

    def store(self, coupon_id: str, measurement: Measurement) -> Recorded:
        return self._put({coupon_id: measurement}, ())

    def skip(self, coupon_id: str) -> Recorded:
        """The coupon is lost or broken: stored as skipped, not asked again in this session."""
        return self._put({}, (coupon_id,))

    def _put(self, measurements, skipped) -> Recorded:
        done = store_values(self.profile, self.kind, self.coupon_set, measurements, skipped,
                            number=self.session_number, path=self.path, material=self.material)
        if self.last is None:
            self.joined = done.added_to_existing  # the session was there before this recording
        self.session_number, self.last = done.session_number, done
        self.measured += list(measurements)
        self.skipped += list(skipped)
        return done

    def summary(self) -> str:
        """What this recording kept and what the session still lacks (one line)."""
        if self.last is None:
            return "nothing stored"
        kept = f"kept {len(self.measured)} values typed now ({id_list(self.measured)})"
        if self.skipped:
            kept += f" and {len(self.skipped)} skipped ({id_list(self.skipped)})"
        return f"{kept} in {self.last.path}; {session_state(self.last.session, self.last.session_number)}"
