"""The calibration screen: type each coupon's measurement, see the fitted curve, store the session.

Every check and every number comes from :mod:`fourdmesh.calibration`: a value is accepted exactly
when ``parse_measurement`` (what the CLI prompt uses) accepts it, the curve is ``session_fit``
of the values so far, and storing is a ``Recorder`` as at the prompt. A value is stored at once
when it is entered (Enter, or leaving its field), so closing the terminal or killing the
screen keeps it; Ctrl+S stores the fields still being edited and leaves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical, VerticalScroll
from textual.widgets import Footer, Header, Input, Label, Static

from .. import calibration as cal
from ..errors import UserError
from .dialogs import ConfirmScreen
from .plot import curve_plot


@dataclass
class Saved:
    recorded: cal.Recorded
    count: int


def _input_id(coupon_id: str) -> str:
    return f"m-{coupon_id}"


class CalibrationApp(App[Saved | None]):
    """Record measurements of ``target`` (:func:`calibrate.record_target`); returns what was stored, or None.

    Coupons the target already has measured are listed with their stored values and drawn in the
    curve, but not asked again (they are kept as stored).
    """

    CSS_PATH = "calibrate.tcss"
    TITLE = "fourdmesh calibrate record"
    BINDINGS = [
        Binding("ctrl+s", "save", "Save", priority=True),
        Binding("ctrl+k", "skip", "Lost coupon", priority=True),
        Binding("escape", "leave", "Quit"),
        Binding("ctrl+q", "leave", "Quit", show=False, priority=True),
    ]

    def __init__(self, profile, kind: str, target: cal.RecordTarget, *, path=None,
                 material: str | None = None, values: dict[str, str] | None = None):
        super().__init__()
        self.profile, self.kind, self.target = profile, kind, target
        self.coupon_set = target.coupon_set
        self.path, self.material = path, material
        self.coupons = target.to_ask()
        self.recorder = cal.Recorder.for_target(profile, kind, target, path=path, material=material)
        self.stored_now: dict[str, cal.Measurement] = {}  # stored by this screen (also in self.valid)
        self.texts: dict[str, str] = dict(values or {})
        self.valid: dict[str, cal.Measurement] = {}
        self.errors: dict[str, str] = {}
        self.fit: cal.CurveFit | None = None

    def compose(self) -> ComposeResult:
        yield Header()
        unit = ("final length, mm" if self.kind == "shrinkage"
                else "bend angle in degrees, or chord,height in mm")
        kept = (f"; {len(self.target.measured)} coupons measured before are kept"
                if self.target.measured else "")
        yield Static(f"{self.kind} coupons: {self.target.description}\n"
                     f"measurement: {unit}; Enter (or leaving the field) stores it at once; "
                     f"Ctrl+K marks a lost coupon; an empty field is left for later{kept}", id="intro")
        with Horizontal(id="body"):
            with VerticalScroll(id="coupons"):
                for coupon in self.coupon_set.ordered():
                    stored = self.target.stored.get(coupon.id)
                    skipped = coupon.id in self.target.skipped
                    with Horizontal(classes="row stored" if stored or skipped else "row"):
                        yield Label(self._label(coupon), classes="coupon")
                        if stored or skipped:
                            text = cal.measurement_text(coupon, stored) if stored else "skipped (lost or broken)"
                            yield Static(f"stored: {text}", id=f"stored-{coupon.id}", classes="verdict")
                            continue
                        yield Input(self.texts.get(coupon.id, ""), placeholder=self._placeholder(coupon),
                                    id=_input_id(coupon.id))
                        yield Static("", id=f"ok-{coupon.id}", classes="verdict")
            with Vertical(id="fit-box"):
                yield Static("", id="fit")
        yield Static("", id="detail")
        yield Footer()

    def _label(self, coupon: cal.Coupon) -> str:
        s = coupon.spec
        what = f"{s.layer_height_mm:g} mm" if self.kind == "shrinkage" else f"{s.actuator_layers} layers"
        return f"{coupon.id:>4}  {what:>9}  copy {s.replicate}  dots {s.dots_left}+{s.dots_right}"

    def _placeholder(self, coupon: cal.Coupon) -> str:
        if self.kind == "shrinkage":
            return f"mm (printed {coupon.length_mm:g})"
        return "deg, or chord,height"

    def on_mount(self) -> None:
        self.query_one("#fit-box").border_title = "fitted curve"
        for coupon in self.coupons:
            self._check(coupon, self.texts.get(coupon.id, ""))
        self._refit()
        if self.coupons:
            self.query_one(f"#{_input_id(self.coupons[0].id)}", Input).focus()

    # -- validation as you type ------------------------------------------------------------------
    def on_input_changed(self, event: Input.Changed) -> None:
        cid = (event.input.id or "").removeprefix("m-")
        coupon = next((c for c in self.coupons if c.id == cid), None)
        if coupon is None:
            return
        self._check(coupon, event.value)
        self.query_one("#detail", Static).update(self.errors.get(coupon.id, ""))
        self._refit()

    def on_input_submitted(self, event: Input.Submitted) -> None:
        coupon = self._coupon_of(event.input)
        self._store(coupon)
        self._focus_after(coupon)

    def _focus_after(self, coupon: cal.Coupon | None) -> None:
        """The next field still open for typing (a stored one is disabled and passed over)."""
        later = self.coupons[self.coupons.index(coupon) + 1:] if coupon in self.coupons else self.coupons
        for c in later:
            field = self.query_one(f"#{_input_id(c.id)}", Input)
            if not field.disabled:
                field.focus()
                return

    def on_input_blurred(self, event: Input.Blurred) -> None:
        self._store(self._coupon_of(event.input))

    def _coupon_of(self, widget) -> cal.Coupon | None:
        cid = (getattr(widget, "id", None) or "").removeprefix("m-")
        return next((c for c in self.coupons if c.id == cid), None)

    def _store(self, coupon: cal.Coupon | None) -> bool:
        """Store the coupon's entered value at once; False if there is none, it is bad, or refused."""
        if coupon is None or coupon.id in self.stored_now or coupon.id not in self.valid:
            return False
        try:
            self.recorder.store(coupon.id, self.valid[coupon.id])
        except UserError as exc:
            self.notify(f"not stored: {exc}", severity="error")
            return False
        self.stored_now[coupon.id] = self.valid[coupon.id]
        field = self.query_one(f"#{_input_id(coupon.id)}", Input)
        field.disabled = True  # stored values are never replaced
        verdict = self.query_one(f"#ok-{coupon.id}", Static)
        verdict.update(f"{verdict.content} · stored")
        return True

    def _check(self, coupon: cal.Coupon, text: str) -> None:
        if coupon.id in self.stored_now or coupon.id in self.recorder.skipped:
            return
        self.texts[coupon.id] = text
        self.valid.pop(coupon.id, None)
        self.errors.pop(coupon.id, None)
        verdict = self.query_one(f"#ok-{coupon.id}", Static)
        if not text.strip():
            verdict.update("")
            verdict.set_classes("verdict")
            return
        try:
            m = cal.parse_measurement(coupon, text)
        except UserError as exc:
            self.errors[coupon.id] = str(exc)
            verdict.update("✗ refused")
            verdict.set_classes("verdict bad")
            return
        self.valid[coupon.id] = m
        if self.kind == "shrinkage":
            verdict.update(f"✓ alpha {cal.alpha_of(coupon, m.final_length_mm):.3f}")
        else:
            verdict.update(f"✓ {math.degrees(cal.theta_of(coupon, m)):.3f} °/mm")
        verdict.set_classes("verdict good")

    # -- the fit -----------------------------------------------------------------------------------
    def _refit(self) -> None:
        self.fit = self._fit_of({**self.target.stored, **self.valid})
        self.query_one("#fit", Static).update("\n".join(self._fit_lines()))

    def _fit_of(self, measurements: dict) -> cal.CurveFit | None:
        if not measurements:
            return None
        # The fit of a session holding just these values: the same function `calibrate show` uses.
        session = cal.Session(kind=self.kind, coupon_set=self.coupon_set, measurements=measurements)
        return cal.session_fit(session, source="(typed values)")

    def _fit_lines(self) -> list[str]:
        fit = self.fit
        if fit is None:
            return ["no valid measurement yet"]
        if self.kind == "shrinkage":
            scale, name, fmt = 1.0, "alpha", "{:.3f}"
        else:
            scale, name, fmt = math.degrees(1.0), "deg/mm", "{:.3f}"
        xs = [p.x for p in fit.points]
        lines = curve_plot(xs, [p.mean * scale for p in fit.points],
                           lambda x: fit.value(x) * scale, width=48, height=8, y_label=fmt.format)
        lines.append(f"  {name} against {cal.x_label(fit.x_name, xs[0]).split(' ', 1)[1]}: "
                     f"o measured, · fitted, @ both")
        lines.append("")
        for p in fit.points:
            spread = f" ± {p.std * scale:.3f}" if p.n > 1 else ""
            lines.append(f"{cal.x_label(fit.x_name, p.x):>17}: {fmt.format(p.mean * scale)}{spread} (n={p.n}), "
                         f"fit {fmt.format(p.fitted * scale)} ± {p.sigma * scale:.3f}")
        lines.append("")
        lines.append(fit.quality())
        lines += [f"WARNING: {w}" for w in fit.warnings]
        return lines

    # -- save and quit -----------------------------------------------------------------------------
    def _pending(self) -> list[str]:
        """Coupons with text typed but not stored (being edited, or refused)."""
        return [cid for cid, text in self.texts.items()
                if text.strip() and cid not in self.stored_now and cid not in self.recorder.skipped]

    def _result(self) -> Saved | None:
        return Saved(self.recorder.recorded, len(self.recorder.measured)) if self.recorder.last else None

    def action_save(self) -> None:
        if self.errors:
            first = next(iter(self.errors))
            self.notify(f"not saved: {self.errors[first]} (fix or clear it)", severity="error")
            return
        for coupon in self.coupons:
            self._store(coupon)
        if self._pending():
            return  # refused by the file (told in a notification); the screen stays
        if self.recorder.last is None:
            self.notify("nothing to save: type at least one measurement", severity="warning")
            return
        self.exit(self._result())

    def action_skip(self) -> None:
        """The focused coupon is lost or broken: stored as skipped at once, not asked again."""
        coupon = self._coupon_of(self.focused)
        if coupon is None or coupon.id in self.stored_now:
            return
        try:
            self.recorder.skip(coupon.id)
        except UserError as exc:
            self.notify(f"not stored: {exc}", severity="error")
            return
        self.valid.pop(coupon.id, None)
        self.errors.pop(coupon.id, None)
        field = self.query_one(f"#{_input_id(coupon.id)}", Input)
        field.value, field.disabled = "", True
        self.query_one(f"#ok-{coupon.id}", Static).update("skipped (lost or broken) · stored")
        self._refit()
        self._focus_after(coupon)

    def action_leave(self) -> None:
        pending = self._pending()
        if not pending:
            self.exit(self._result())
            return

        def answered(yes: bool | None) -> None:
            if yes:
                self.exit(self._result())

        kept = len(self.recorder.measured)
        self.push_screen(ConfirmScreen(f"Quit? {kept} values entered are stored; the {len(pending)} still being "
                                       f"edited ({cal.id_list(pending)}) are not.",
                                       yes="Quit, drop those", no="Back", danger=True), answered)
