"""The calibration screen: validation as you type, the fit redrawn, save through calibrate.py."""

from __future__ import annotations

import asyncio
import math

import pytest

from fourdmesh import calibration as cal
from fourdmesh.profile import load_profile
from fourdmesh.tui.calibrate_app import CalibrationApp
from fourdmesh.tui.dialogs import ConfirmScreen
from fourdmesh.tui.plot import BOTH, CURVE, POINT, curve_plot

SIZE = (140, 44)


@pytest.fixture
def profile():
    return load_profile("stacker_s4")


@pytest.fixture
def cal_path(tmp_path, monkeypatch):
    monkeypatch.delenv(cal.ENV_CALIBRATION, raising=False)
    return tmp_path / "cal.yaml"


def run(scenario):
    return asyncio.run(scenario())


async def type_into(pilot, app, cid: str, text: str) -> None:
    app.query_one(f"#m-{cid}").focus()
    await pilot.pause()
    await pilot.press(*text)
    await pilot.pause()


async def paste_into(pilot, app, cid: str, text: str) -> None:
    """As if pasted: the field's value changes in one step (same Changed message as typing)."""
    app.query_one(f"#m-{cid}").value = text
    await pilot.pause()


def stored_in(path) -> dict[str, float]:
    """What the file holds in its last session, read as another process would."""
    if not path.exists():
        return {}
    m = cal.load_calibration(path).sessions[-1].measurements
    return {cid: v.final_length_mm if v.final_length_mm is not None else v.angle_deg for cid, v in m.items()}


def verdict(app, cid: str) -> str:
    return str(app.query_one(f"#ok-{cid}").content)


def test_values_are_checked_as_typed_and_saved_through_calibrate(profile, cal_path):
    target = cal.record_target(profile, "shrinkage", path=cal_path)
    app = CalibrationApp(profile, "shrinkage", target, path=cal_path)
    # Three copies at 0.1 mm and one at 0.3 mm; C2's first try is longer than printed.
    values = {"C1": "46.8", "C2": "47.0", "C3": "47.2", "C13": "52.9"}

    async def scenario():
        async with app.run_test(size=SIZE) as pilot:
            await type_into(pilot, app, "C1", values["C1"])
            assert verdict(app, "C1").startswith("✓ alpha 0.633")
            fit_one = str(app.query_one("#fit").content)
            assert "0.1 mm layers: 0.633 (n=1)" in fit_one

            await type_into(pilot, app, "C2", "61")  # leaving C1's field stores it at once
            assert stored_in(cal_path) == {"C1": 46.8} and "stored" in verdict(app, "C1")
            assert verdict(app, "C2") == "✗ refused"
            assert "longer than the 60 mm printed" in str(app.query_one("#detail").content)
            await pilot.press("ctrl+s")  # refused while a value is bad
            await pilot.pause()
            assert app.is_running and stored_in(cal_path) == {"C1": 46.8}  # the bad value is never stored
            await pilot.press("backspace", "backspace", *values["C2"])
            await pilot.pause()
            assert verdict(app, "C2").startswith("✓")

            for cid in ("C3", "C13"):
                await paste_into(pilot, app, cid, values[cid])
            fit_text = str(app.query_one("#fit").content)
            assert "0.3 mm layers: 0.803 (n=1)" in fit_text and "(n=3)" in fit_text
            assert str(app.fit.points[0].n) == "3"
            await pilot.press("ctrl+s")
            await pilot.pause()
        return app.return_value

    saved = run(scenario)
    assert saved.count == 4 and saved.recorded.path == cal_path
    stored = cal.load_calibration(cal_path).sessions[-1].measurements
    assert {cid: m.final_length_mm for cid, m in stored.items()} == {k: float(v) for k, v in values.items()}
    # What the screen drew is what `calibrate show` fits from the file.
    fit = cal.shrinkage_fit(cal.load_calibration(cal_path))
    assert [p.mean for p in fit.points] == pytest.approx([p.mean for p in app.fit.points])


def test_bending_angles_and_chords_and_quitting_stores_nothing(profile, cal_path):
    target = cal.record_target(profile, "bending", path=cal_path)
    app = CalibrationApp(profile, "bending", target, path=cal_path)
    coupon = target.coupon_set.coupon("C1")

    async def scenario():
        async with app.run_test(size=SIZE) as pilot:
            await type_into(pilot, app, "C1", "30")
            expected = math.degrees(cal.theta_of(coupon, cal.Measurement(angle_deg=30)))
            assert verdict(app, "C1") == f"✓ {expected:.3f} °/mm"
            await paste_into(pilot, app, "C2", "30,6")
            assert verdict(app, "C2").startswith("✓")
            await paste_into(pilot, app, "C3", "400")
            assert "outside 0-360" in str(app.query_one("#detail").content)
            await pilot.press("escape")
            await pilot.pause()
            assert isinstance(app.screen, ConfirmScreen)
            box = app.screen.query_one(".dialog").region  # centred over the table, not in a corner
            assert abs(box.x + box.width / 2 - SIZE[0] / 2) <= 1 and abs(box.y + box.height / 2 - SIZE[1] / 2) <= 1
            await pilot.press("y")
            await pilot.pause()
        return app.return_value

    assert run(scenario) is None
    assert not cal_path.exists()


def test_a_half_measured_session_shows_and_fits_what_it_stored(profile, cal_path):
    patterns, coupon_set = cal.shrinkage_coupons(profile, layer_heights=[0.1, 0.3], copies=2)
    cal.add_coupon_session(profile, coupon_set, path=cal_path)
    first = {"C1": cal.Measurement(final_length_mm=46.8), "C3": cal.Measurement(final_length_mm=52.9)}
    cal.record_measurements(profile, "shrinkage", first, coupon_set=coupon_set, path=cal_path)
    target = cal.record_target(profile, "shrinkage", path=cal_path)
    assert dict(target.stored) == first and [c.id for c in target.to_ask()] == ["C2", "C4"]
    app = CalibrationApp(profile, "shrinkage", target, path=cal_path)

    async def scenario():
        async with app.run_test(size=SIZE) as pilot:
            await pilot.pause()
            assert not app.query("#m-C1") and "46.8 mm" in str(app.query_one("#stored-C1").content)
            # Before anything is typed the curve already holds the two stored coupons.
            assert [(p.x, p.n) for p in app.fit.points] == [(0.1, 1), (0.3, 1)]
            await paste_into(pilot, app, "C2", "47.4")
            assert [p.n for p in app.fit.points] == [2, 1]
            c1, c2 = coupon_set.coupon("C1"), coupon_set.coupon("C2")
            both = (cal.alpha_of(c1, 46.8) + cal.alpha_of(c2, 47.4)) / 2
            assert app.fit.points[0].mean == pytest.approx(both)
            await pilot.press("ctrl+s")
            await pilot.pause()
        return app.return_value

    saved = run(scenario)
    assert saved.count == 1 and saved.recorded.added_to_existing
    stored = cal.load_calibration(cal_path).sessions[-1].measurements
    assert {cid: m.final_length_mm for cid, m in stored.items()} == {"C1": 46.8, "C2": 47.4, "C3": 52.9}
    fit = cal.shrinkage_fit(cal.load_calibration(cal_path))
    assert [p.mean for p in fit.points] == pytest.approx([p.mean for p in app.fit.points])


def test_curve_plot_marks_points_and_curve():
    rows = curve_plot([0.1, 0.2, 0.3], [0.78, 0.80, 0.85], lambda x: 0.7 + 0.5 * x, width=21, height=5)
    grid = [r.split("|", 1)[1] for r in rows[:-1]]
    assert len(grid) == 5 and all(len(r) == 21 for r in grid)
    assert rows[0].startswith("0.850") and rows[4].startswith("0.750")
    # The curve runs from the bottom-left (0.75) to the top-right (0.85), through the middle point.
    assert grid[4][0] == CURVE and grid[0][20] == BOTH and grid[2][10] == BOTH
    assert grid[3][0] == POINT  # 0.78 at x=0.1 sits one row above the curve's 0.75
    assert curve_plot([], [], lambda x: x) == []


def test_record_tui_without_a_terminal_says_so(capsys, cal_path):
    from fourdmesh.cli import main

    assert main(["calibrate", "record", "shrinkage", "--tui", "--calibration", str(cal_path)]) == 2
    assert "needs a terminal" in capsys.readouterr().err and not cal_path.exists()


def test_each_entered_value_is_in_the_file_at_once_and_quitting_keeps_it(profile, cal_path):
    """Enter (or leaving the field) stores the value while the screen runs; quitting keeps what was entered."""
    _, coupon_set = cal.shrinkage_coupons(profile, layer_heights=[0.1, 0.3], copies=2)
    cal.add_coupon_session(profile, coupon_set, path=cal_path)
    target = cal.record_target(profile, "shrinkage", path=cal_path)
    app = CalibrationApp(profile, "shrinkage", target, path=cal_path)

    async def scenario():
        async with app.run_test(size=SIZE) as pilot:
            await type_into(pilot, app, "C1", "46.8")
            assert stored_in(cal_path) == {}  # still being typed: nothing stored yet
            await pilot.press("enter")
            await pilot.pause()
            assert stored_in(cal_path) == {"C1": 46.8}  # in the file while the screen still runs
            assert app.query_one("#m-C1").disabled and "stored" in verdict(app, "C1")
            assert app.focused.id == "m-C2"
            await pilot.press("ctrl+k")  # C2 is lost
            await pilot.pause()
            assert cal.load_calibration(cal_path).sessions[-1].skipped == ["C2"]
            await type_into(pilot, app, "C3", "70")  # refused: longer than printed
            await pilot.press("enter")
            await pilot.pause()
            await paste_into(pilot, app, "C4", "52.9")  # typed, not entered
            await pilot.press("escape")
            await pilot.pause()
            assert isinstance(app.screen, ConfirmScreen)
            assert "1 values entered are stored" in str(app.screen.question) and "C3, C4" in app.screen.question
            await pilot.press("y")
            await pilot.pause()
        return app.return_value

    saved = run(scenario)
    assert saved.count == 1 and saved.recorded.session_number == 1
    session = cal.load_calibration(cal_path).sessions[-1]
    assert session.status == "open" and {k: m.final_length_mm for k, m in session.measurements.items()} == {"C1": 46.8}
    # The screen opened again asks only for the rest, and the session completes there.
    again = cal.record_target(profile, "shrinkage", path=cal_path)
    assert [c.id for c in again.to_ask()] == ["C3", "C4"] and again.session_number == 1
    app2 = CalibrationApp(profile, "shrinkage", again, path=cal_path)

    async def finish():
        async with app2.run_test(size=SIZE) as pilot:
            await pilot.pause()
            assert not app2.query("#m-C1") and not app2.query("#m-C2")
            await paste_into(pilot, app2, "C3", "52.9")
            await paste_into(pilot, app2, "C4", "53.1")
            await pilot.press("ctrl+s")
            await pilot.pause()
        return app2.return_value

    assert run(finish).count == 2
    session = cal.load_calibration(cal_path).sessions[-1]
    assert session.status == "complete" and sorted(session.measurements) == ["C1", "C3", "C4"]
