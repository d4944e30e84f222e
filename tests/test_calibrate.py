"""Calibration: coupons, recorded measurements, fits, and what the designs receive."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st

from fourdmesh import calibration as cal
from fourdmesh import defaults
from fourdmesh.errors import ProfileError, UserError
from fourdmesh.pattern.model import BlockKind, FlatMesh
from fourdmesh.profile import load_profile


@pytest.fixture(autouse=True)
def data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("FOURDMESH_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.delenv(cal.ENV_CALIBRATION, raising=False)
    return tmp_path / "data"


@pytest.fixture(scope="module")
def s4():
    return load_profile("stacker_s4")


def _cli(*args: str, input: str | None = None, env_dir=None) -> subprocess.CompletedProcess:
    import os

    env = dict(os.environ)
    if env_dir is not None:
        env["FOURDMESH_DATA_DIR"] = str(env_dir)
    return subprocess.run([sys.executable, "-m", "fourdmesh", *args], input=input, capture_output=True,
                          text=True, timeout=60, env=env)


# Measured alphas that rise with layer thickness (as the paper's Fig. 5) and a spread across copies.
ALPHA = {0.1: 0.74, 0.15: 0.79, 0.2: 0.83, 0.25: 0.88, 0.3: 0.90}
SPREAD = {1: -0.004, 2: 0.0, 3: 0.004}


def _final_length(coupon, alpha: float) -> float:
    return 2 * coupon.passive_end_mm + alpha * coupon.actuator_length_mm


def _shrinkage_values(coupon_set, alpha=ALPHA) -> list[str]:
    return [f"{c.id}={_final_length(c, alpha[c.spec.layer_height_mm] + SPREAD[c.spec.replicate]):.4f}"
            for c in coupon_set.ordered()]


# -- coupons -------------------------------------------------------------------------------


def test_shrinkage_coupons_are_the_papers_samples(s4):
    patterns, coupon_set = cal.shrinkage_coupons(s4)
    assert [p.layer_height_mm for p in patterns] == [0.1, 0.15, 0.2, 0.25, 0.3]
    assert len(coupon_set.coupons) == 15
    for pattern in patterns:
        n = round(4.0 / pattern.layer_height_mm)
        for edge in range(len(pattern.flat.edges)):
            blocks = [b for b in pattern.blocks if b.edge == edge and b.layers[0] == 0]
            kinds = sorted((b.kind.value, b.raster_angle_rad) for b in blocks)
            assert kinds == [("actuator", 0.0), ("passive", math.pi / 2), ("passive", math.pi / 2)]
            xs = np.vstack([b.outline for b in blocks])[:, 0]
            ys = np.vstack([b.outline for b in blocks])[:, 1]
            assert xs.max() - xs.min() == pytest.approx(60.0)
            assert ys.max() - ys.min() == pytest.approx(7.3)
            assert all(b.layers == (0, n) for b in blocks)
            actuator = next(b for b in blocks if b.kind is BlockKind.ACTUATOR)
            assert np.ptp(actuator.outline[:, 0]) == pytest.approx(60.0 - 2 * 12.0)


def test_every_coupon_carries_its_number_in_dots(s4):
    patterns, coupon_set = cal.shrinkage_coupons(s4)
    size = cal.dot_size_mm(s4)
    for pattern, group in zip(patterns, _groups(coupon_set)):
        top = pattern.n_layers - 1
        for edge, coupon in enumerate(group):
            dots = [b for b in pattern.blocks if b.edge == edge and b.layers == (top, top + 1)]
            assert len(dots) == coupon.spec.number
            body = [b for b in pattern.blocks if b.edge == edge and b.layers[0] == 0]
            passive = [b for b in body if b.kind is BlockKind.PASSIVE]
            for dot in dots:
                assert np.ptp(dot.outline[:, 0]) == pytest.approx(size)
                # Every dot sits on a passive end, none on the actuator.
                assert any(_inside(dot.outline, p.outline) for p in passive)


def _groups(coupon_set):
    out: dict[float, list] = {}
    for c in coupon_set.ordered():
        out.setdefault(c.spec.layer_height_mm, []).append(c)
    return list(out.values())


def _inside(inner: np.ndarray, outer: np.ndarray) -> bool:
    lo, hi = outer.min(axis=0) - 1e-9, outer.max(axis=0) + 1e-9
    return bool(np.all(inner >= lo) and np.all(inner <= hi))


def test_bending_coupons_put_constraint_over_the_actuator_layers(s4):
    patterns, coupon_set = cal.bending_coupons(s4, actuator_layers=(2, 6, 10), copies=2)
    assert len(patterns) == 1 and patterns[0].layer_height_mm == s4.process.layer_height_mm
    pattern = patterns[0]
    for edge, coupon in enumerate(coupon_set.ordered()):
        k, n = coupon.spec.actuator_layers, coupon.spec.n_layers
        assert n == 20
        act = [b for b in pattern.blocks if b.edge == edge and b.kind is BlockKind.ACTUATOR]
        con = [b for b in pattern.blocks if b.edge == edge and b.kind is BlockKind.CONSTRAINT]
        assert [b.layers for b in act] == [(0, k)] and [b.layers for b in con] == [(k, n)]
        assert act[0].raster_angle_rad == 0.0 and con[0].raster_angle_rad == pytest.approx(math.pi / 2)
        np.testing.assert_allclose(act[0].outline, con[0].outline)


def test_coupons_refuse_impossible_sets(s4):
    with pytest.raises(UserError, match="nozzle"):
        cal.shrinkage_coupons(s4, layer_heights=(0.2, 0.9))
    with pytest.raises(UserError, match="constraint layer"):
        cal.bending_coupons(s4, actuator_layers=(2, 20))
    with pytest.raises(UserError, match="identification dots"):
        cal.shrinkage_coupons(s4, copies=4)
    small = load_profile("generic_marlin")
    with pytest.raises(UserError, match="printable"):
        cal.shrinkage_coupons(small, copies=30, layer_heights=(0.1, 0.2))


def test_coupon_map_numbers_every_position(s4):
    _, coupon_set = cal.bending_coupons(s4)
    text = cal.coupon_map_text(coupon_set)
    assert "front [ C1  ] [ C2  ] [ C3  ]" in text and "back  [ C13 ] [ C14 ] [ C15 ]" in text
    assert "C15 (10 actuator layers, copy 3; 8+7 dots; row 5, column 3)" in text


def test_mixed_layer_heights_stack_into_one_print(s4):
    patterns, coupon_set = cal.shrinkage_coupons(s4, layer_heights=(0.1, 0.3), copies=1)
    toolpaths = cal.coupon_toolpaths(patterns, s4)
    z = [layer.z_mm for layer in toolpaths.layers]
    assert z == sorted(z)
    by_height = {h: [l for l in toolpaths.layers if l.height_mm == h] for h in (0.1, 0.3)}
    # 4 mm of layers plus the layer of dots, each group at its own height.
    assert len(by_height[0.1]) == 41 and len(by_height[0.3]) == 14
    assert by_height[0.1][-1].z_mm == pytest.approx(4.1)
    assert by_height[0.3][-1].z_mm == pytest.approx(4.2)


# -- measurements ----------------------------------------------------------------------------


def test_alpha_from_the_overall_length(s4):
    _, coupon_set = cal.shrinkage_coupons(s4)
    c1 = coupon_set.coupon("C1")
    # 12 + 12 mm passive ends keep their length; the 36 mm actuator shrinks to 28.8 mm.
    assert cal.alpha_of(c1, 52.8) == pytest.approx(0.8)
    assert cal.validate_measurement("shrinkage", c1, "52.8 mm") == pytest.approx(52.8)


def test_bend_angle_from_chord_and_height():
    # A half circle: chord 2r, height r.
    assert cal.arc_angle_deg(20.0, 10.0) == pytest.approx(180.0)
    # A quarter circle of radius 10: chord 10*sqrt(2), height 10*(1 - cos 45deg).
    assert cal.arc_angle_deg(10 * math.sqrt(2), 10 * (1 - math.cos(math.pi / 4))) == pytest.approx(90.0)
    assert cal.arc_length_mm(20.0, 10.0) == pytest.approx(math.pi * 10)
    # Beyond a half circle the height exceeds half the chord: 270 degrees of a 10 mm circle.
    chord, height = 10 * math.sqrt(2), 10 + 10 * math.cos(math.pi / 4)
    assert cal.arc_angle_deg(chord, height) == pytest.approx(270.0)


@pytest.mark.parametrize("text, problem", [
    ("abc", "not a number"),
    ("", "not a number"),
    ("nan", "not a number"),
    ("60.5", "longer than the 60 mm printed"),
    ("41.9", "plausible minimum 42 mm"),
    ("-3", "not positive"),
])
def test_bad_shrinkage_values_refused(s4, text, problem):
    _, coupon_set = cal.shrinkage_coupons(s4)
    with pytest.raises(UserError, match=problem):
        cal.validate_measurement("shrinkage", coupon_set.coupon("C4"), text)


@pytest.mark.parametrize("text, problem", [
    ("ten", "not a number"),
    ("-5", "outside 0-360"),
    ("361", "outside 0-360"),
    ("37,x", "height: 'x' is not a number"),
    ("40,5", "longer than the 36 mm bent section"),
    ("30,25", "longer than the 36 mm printed"),
    ("10,0.5", "under half"),
])
def test_bad_bending_values_refused(s4, text, problem):
    _, coupon_set = cal.bending_coupons(s4)
    with pytest.raises(UserError, match=problem):
        cal.validate_measurement("bending", coupon_set.coupon("C2"), text)


def test_good_bending_values(s4):
    _, coupon_set = cal.bending_coupons(s4)
    c = coupon_set.coupon("C2")
    assert cal.validate_measurement("bending", c, "35deg") == 35.0
    angle = cal.validate_measurement("bending", c, "30, 4")
    assert angle == pytest.approx(math.degrees(4 * math.atan(8 / 30)))


# -- recording and fitting -----------------------------------------------------------------------


def test_recorded_values_are_stored_and_fitted(s4, data_dir):
    _, coupon_set = cal.shrinkage_coupons(s4)
    measurements = cal.parse_assignments(coupon_set, _shrinkage_values(coupon_set))
    path = cal.record_measurements(s4, "shrinkage", measurements, coupon_set=coupon_set).path
    assert path == data_dir / "calibration" / "stacker_s4-pla.yaml"
    stored = yaml.safe_load(path.read_text())["sessions"][0]["measurements"]
    assert stored["C1"]["final_length_mm"] == pytest.approx(_final_length(coupon_set.coupon("C1"), 0.736), abs=1e-4)
    fit = cal.shrinkage_fit(cal.load_calibration(path))
    for p in fit.points:
        assert p.n == 3
        assert p.mean == pytest.approx(ALPHA[p.x], abs=1e-5) and p.fitted == pytest.approx(p.mean)
        assert p.std == pytest.approx(0.004, abs=1e-5)
    assert fit.warnings == ()
    choice = cal.shrinkage_choice(s4)
    assert choice.calibrated and choice.layer_height_mm == 0.1
    assert choice.alpha == pytest.approx(0.74, abs=1e-5) and 0 < choice.alpha_sigma < 0.01
    assert str(path) in choice.source


def test_second_session_keeps_the_first(s4):
    _, coupon_set = cal.shrinkage_coupons(s4, layer_heights=(0.1, 0.2, 0.3), copies=1)
    first = cal.parse_assignments(coupon_set, ["C1=50", "C2=52", "C3=54"])
    path = cal.record_measurements(s4, "shrinkage", first, coupon_set=coupon_set).path
    second = cal.parse_assignments(coupon_set, ["C1=51", "C2=53", "C3=55"])
    cal.record_measurements(s4, "shrinkage", second, coupon_set=coupon_set)
    sessions = cal.load_calibration(path).sessions
    assert [s.measurements["C1"].final_length_mm for s in sessions] == [50, 51]
    assert [s.measurements["C3"].final_length_mm for s in sessions] == [54, 55]
    # The fit follows the latest session.
    assert cal.shrinkage_choice(s4).alpha == pytest.approx((51 - 24) / 36)


def test_coupons_made_then_measured_fill_one_session(s4):
    _, coupon_set = cal.bending_coupons(s4, actuator_layers=(2, 6, 10), copies=1)
    path = cal.add_coupon_session(s4, coupon_set)
    target = cal.record_target(s4, "bending")
    assert target.coupon_set == coupon_set and "printed, not yet measured" in target.description
    found = target.coupon_set
    done = cal.record_measurements(s4, "bending", cal.parse_assignments(found, ["C1=10", "C2=30", "C3=45"]),
                                   coupon_set=found)
    assert done.added_to_existing and done.session_number == 1
    sessions = cal.load_calibration(path).sessions
    assert len(sessions) == 1 and sessions[0].printed and sessions[0].measured
    curve = cal.bending_curve(s4)
    assert curve.calibrated and [k for k, _ in curve.points] == [2, 6, 10]
    assert [t for _, t in curve.points] == pytest.approx([math.radians(a) / 36 for a in (10, 30, 45)])


def test_a_measurement_stopped_half_way_is_completed_not_replaced(s4):
    _, coupon_set = cal.shrinkage_coupons(s4, layer_heights=(0.1, 0.2, 0.3), copies=1)
    cal.add_coupon_session(s4, coupon_set)
    cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupon_set, ["C1=50"]), coupon_set=coupon_set)
    target = cal.record_target(s4, "shrinkage")
    assert [c.id for c in target.to_ask()] == ["C2", "C3"] and "1 of 3" in target.description
    rest = cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupon_set, ["C2=52", "C3=54"]),
                                   coupon_set=coupon_set)
    assert rest.added_to_existing
    again = cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupon_set, ["C1=51"]),
                                    coupon_set=coupon_set)
    assert not again.added_to_existing and again.session_number == 2
    sessions = cal.load_calibration(again.path).sessions
    assert {k: m.final_length_mm for k, m in sessions[0].measurements.items()} == {"C1": 50, "C2": 52, "C3": 54}
    assert set(sessions[1].measurements) == {"C1"}


def test_a_failed_write_keeps_the_old_file(s4, monkeypatch):
    _, coupon_set = cal.shrinkage_coupons(s4, layer_heights=(0.1, 0.2), copies=1)
    done = cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupon_set, ["C1=50"]),
                                   coupon_set=coupon_set)
    before = done.path.read_text()

    def broken(_cal):
        raise OSError("disk full")

    from fourdmesh.calibration import data as calibration_data  # where save_calibration looks it up

    monkeypatch.setattr(calibration_data, "calibration_to_yaml", broken)
    with pytest.raises(OSError):
        cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupon_set, ["C2=52"]), coupon_set=coupon_set)
    assert done.path.read_text() == before
    assert [p.name for p in done.path.parent.iterdir()] == [done.path.name]


def test_non_monotone_points_warn_and_too_few_warn(s4):
    _, coupon_set = cal.shrinkage_coupons(s4, layer_heights=(0.1, 0.2, 0.3), copies=2)
    values = {0.1: 0.78, 0.2: 0.90, 0.3: 0.84}  # 0.2 mm well above 0.3 mm, copies agree within 0.002
    items = [f"{c.id}={_final_length(c, values[c.spec.layer_height_mm] + 0.001 * c.spec.replicate):.4f}"
             for c in coupon_set.ordered()]
    cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupon_set, items), coupon_set=coupon_set)
    choice = cal.shrinkage_choice(s4)
    assert any("not monotone" in w for w in choice.warnings)
    fit = cal.shrinkage_fit(cal.load_calibration(cal.calibration_path(s4)))
    fitted = [p.fitted for p in fit.points]
    assert fitted == sorted(fitted) and fitted[1] == pytest.approx(fitted[2])  # pooled: 0.87
    few = cal.fit_curve({1.0: [0.5], 2.0: [0.6]}, quantity="q", x_name="actuator_layers",
                        expect_increasing=True, resolution=0.01)
    assert any("at least 3" in w for w in few.warnings)


def test_isotonic_fit_pools_violators():
    fit = cal.fit_curve({1: [1.0], 2: [3.0], 3: [2.0], 4: [4.0]}, quantity="q", x_name="actuator_layers",
                        expect_increasing=True, resolution=0.01)
    assert [p.fitted for p in fit.points] == pytest.approx([1.0, 2.5, 2.5, 4.0])
    assert fit.residual_rms == pytest.approx(math.sqrt(0.5 / 4))


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.floats(-10, 10), st.integers(1, 5)), min_size=1, max_size=12))
def test_isotonic_fit_is_monotone_and_keeps_the_weighted_mean(samples):
    y = np.array([v for v, _ in samples])
    w = np.array([n for _, n in samples], dtype=float)
    fitted = cal.pava(y, w)
    assert np.all(np.diff(fitted) >= -1e-9)
    assert np.sum(w * fitted) == pytest.approx(np.sum(w * y), abs=1e-6)
    # No monotone sequence does better than the fit: try the sorted data and the constant mean.
    sse = np.sum(w * (y - fitted) ** 2)
    for other in (np.sort(y), np.full_like(y, np.sum(w * y) / np.sum(w))):
        assert sse <= np.sum(w * (y - other) ** 2) + 1e-9


def test_extrapolation_refused_unless_forced(s4):
    _, coupon_set = cal.shrinkage_coupons(s4)
    cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupon_set, _shrinkage_values(coupon_set)),
                            coupon_set=coupon_set)
    inside = cal.shrinkage_choice(s4, layer_height_mm=0.2)
    assert inside.alpha == pytest.approx(0.83, abs=1e-5)
    with pytest.raises(UserError, match="outside the measured range 0.1-0.3"):
        cal.shrinkage_choice(s4, layer_height_mm=0.05)
    forced = cal.shrinkage_choice(s4, layer_height_mm=0.05, allow_extrapolation=True)
    assert forced.alpha == pytest.approx(0.74 - 0.05 * (0.79 - 0.74) / 0.05, abs=1e-5)
    assert "EXTRAPOLATED" in forced.source


def test_without_calibration_the_documented_defaults(s4):
    choice = cal.shrinkage_choice(s4)
    assert not choice.calibrated and "uncalibrated" in choice.source and "defaults.py" in choice.source
    assert (choice.layer_height_mm, choice.alpha) == min(defaults.DEFAULT_SHRINKAGE_RATIO.items(),
                                                         key=lambda kv: kv[1])
    curve = cal.bending_curve(s4)
    assert not curve.calibrated and "uncalibrated" in curve.source
    assert dict(curve.points) == defaults.DEFAULT_BENDING_RAD_PER_MM


# -- the file ----------------------------------------------------------------------------------


def _stored(s4, tmp_path):
    _, coupon_set = cal.shrinkage_coupons(s4, layer_heights=(0.1, 0.2, 0.3), copies=1)
    path = tmp_path / "cal.yaml"
    cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupon_set, ["C1=50", "C2=52", "C3=54"]),
                            coupon_set=coupon_set, path=path)
    return path


@pytest.mark.parametrize("edit, expect", [
    (lambda t: t.replace("sessions:", "sessions: [", 1), "YAML syntax error at line"),
    (lambda t: t.replace("final_length_mm: 52.0", "final_length_mm: 70.0"),
     "field 'sessions.0.measurements.C2.final_length_mm': 70 mm is longer than the 60 mm printed"),
    (lambda t: t.replace("final_length_mm: 52.0", "final_length_mm: long"), "field 'sessions.0.measurements.C2"),
    (lambda t: t.replace("length_mm: 60.0", "lenght_mm: 60.0", 1), "unknown field"),
    (lambda t: t.replace("material: pla", "material: [pla]"), "field 'material'"),
    (lambda t: "just text\n", "a calibration is a YAML mapping"),
    (lambda t: t[: len(t) // 2].rsplit("\n", 1)[0] + "\n      C", "fix or remove the file"),  # cut short
    (lambda t: "", "the file is empty"),
])
def test_broken_file_is_one_clear_line(s4, tmp_path, edit, expect):
    path = _stored(s4, tmp_path)
    path.write_text(edit(path.read_text()))
    with pytest.raises(ProfileError) as info:
        cal.shrinkage_choice(s4, path=path)
    message = str(info.value)
    assert message.startswith(str(path)) and expect in message and "\n" not in message


def test_broken_file_on_the_command_line(s4, tmp_path):
    path = _stored(s4, tmp_path)
    path.write_text(path.read_text().replace("final_length_mm: 52.0", "final_length_mm: 20.0"))
    r = _cli("calibrate", "show", "--calibration", str(path))
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr
    assert str(path) in r.stderr and "sessions.0.measurements.C2.final_length_mm" in r.stderr


def test_environment_variable_and_owner_check(s4, tmp_path, monkeypatch):
    path = _stored(s4, tmp_path)
    monkeypatch.setenv(cal.ENV_CALIBRATION, str(path))
    assert cal.shrinkage_choice(s4).alpha == pytest.approx((50 - 24) / 36)
    with pytest.raises(ProfileError, match="calibrates stacker_s4 with pla, not generic_marlin"):
        cal.shrinkage_choice(load_profile("generic_marlin"))
    monkeypatch.setenv(cal.ENV_CALIBRATION, str(tmp_path / "missing.yaml"))
    with pytest.raises(ProfileError, match="no such calibration file"):
        cal.bending_curve(s4)


# -- the command line --------------------------------------------------------------------------


def test_record_interactively_asks_again_for_bad_values(tmp_path):
    answers = "\n".join(["50", "abc", "61", "30", "50.4", "", "q"]) + "\n"
    r = _cli("calibrate", "record", "shrinkage", input=answers, env_dir=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stdout.count("not stored:") == 3
    assert "'abc' is not a number" in r.stdout and "longer than the 60 mm printed" in r.stdout
    assert "shorter than the plausible minimum" in r.stdout and "final length in mm" in r.stdout
    stored = yaml.safe_load((tmp_path / "calibration" / "stacker_s4-pla.yaml").read_text())
    assert stored["sessions"][0]["measurements"] == {"C1": {"final_length_mm": 50.0},
                                                     "C2": {"final_length_mm": 50.4}}


def test_record_bending_interactively_with_chord_and_height(tmp_path):
    answers = "\n".join(["10", "400", "12,1", "30,4", "q"]) + "\n"
    r = _cli("calibrate", "record", "bending", input=answers, env_dir=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "outside 0-360" in r.stdout and "under half" in r.stdout
    assert "bend angle in degrees, or chord,height in mm" in r.stdout
    m = yaml.safe_load((tmp_path / "calibration" / "stacker_s4-pla.yaml").read_text())["sessions"][0]["measurements"]
    assert m == {"C1": {"angle_deg": 10.0}, "C2": {"chord_mm": 30.0, "height_mm": 4.0}}


def test_record_input_ending_early_keeps_what_was_typed(tmp_path):
    r = _cli("calibrate", "record", "shrinkage", input="50\n", env_dir=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "input ended at C2: kept 1 values typed now (C1)" in r.stdout
    assert "session 1 is open: 1 of 15 coupons measured; still missing C2..C15" in r.stdout
    session = cal.load_calibration(tmp_path / "calibration" / "stacker_s4-pla.yaml").sessions[0]
    assert session.status == "open" and {k: m.final_length_mm for k, m in session.measurements.items()} == {"C1": 50}


def test_record_bad_argument_is_one_line_exit_2(data_dir, capsys):
    from fourdmesh import cli

    assert cli.main(["calibrate", "record", "shrinkage", "C1=50", "C2=50.5"]) == 0
    path = data_dir / "calibration" / "stacker_s4-pla.yaml"
    before = path.read_text()
    capsys.readouterr()
    for bad in ("C1=fifty", "C1=70", "C1=10", "C99=50", "C1", "C2=51"):
        assert cli.main(["calibrate", "record", "shrinkage", "C2=50", bad]) == 2, bad
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("fourdmesh: ") and bad.split("=")[0] in err, (bad, err)
    assert path.read_text() == before


def test_record_refuses_retyping_a_coupon_a_half_measured_session_holds(data_dir, capsys):
    from fourdmesh import cli

    assert cli.main(["calibrate", "shrinkage", "--layer-heights", "0.1,0.3", "--copies", "2",
                     "-o", str(data_dir.parent / "c.gcode")]) == 0
    assert cli.main(["calibrate", "record", "shrinkage", "C1=46.8", "C3=52.9"]) == 0
    path = data_dir / "calibration" / "stacker_s4-pla.yaml"
    before = path.read_text()
    capsys.readouterr()
    # A corrected C1 would start a one-coupon session that the fits then follow alone.
    assert cli.main(["calibrate", "record", "shrinkage", "C2=47", "C1=47.5"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "C1: already stored in this session (46.8 mm)" in err and "C2, C4" in err
    assert path.read_text() == before
    assert cli.main(["calibrate", "record", "shrinkage", "C2=47", "C4=53.1"]) == 0
    sessions = cal.load_calibration(path).sessions
    assert len(sessions) == 1 and sorted(sessions[0].measurements) == ["C1", "C2", "C3", "C4"]


def test_show_prints_table_fit_and_plot(tmp_path, capsys):
    from fourdmesh import cli

    values = ["C1=50", "C2=50.2", "C3=49.9", "C4=52", "C7=53.5", "C10=55", "C13=56"]
    assert cli.main(["calibrate", "record", "shrinkage", *values]) == 0
    png = tmp_path / "curves.png"
    capsys.readouterr()
    assert cli.main(["calibrate", "show", "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert "C1 (0.1 mm layers, copy 1" in out and "alpha 0.722" in out
    assert "fit: 5 points from 7 coupons" in out
    assert "shrinkage method uses: 0.1 mm layers" in out
    assert "bending method uses" in out and "uncalibrated" in out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- designs before and after calibration --------------------------------------------------------


def _two_beams(method: str) -> FlatMesh:
    vertices = np.array([[0.0, 0.0], [60.0, 0.0], [130.0, 0.0]])
    edges = np.array([[0, 1], [1, 2]])
    if method == "shrinkage":
        return FlatMesh("shrinkage", vertices, edges, target_length_mm=np.array([57.0, 65.0]),
                        bend_angle_rad=np.zeros(2))
    return FlatMesh("bending", vertices, edges, target_length_mm=np.array([60.0, 70.0]),
                    bend_angle_rad=np.array([math.radians(8), -math.radians(12)]))


def test_shrinkage_design_follows_the_new_alpha(s4):
    from fourdmesh.pattern.actuate import actuate_shrinkage

    def design():
        choice = cal.shrinkage_choice(s4)
        return choice, actuate_shrinkage(_two_beams("shrinkage"), alpha=choice.alpha,
                                         layer_height_mm=choice.layer_height_mm, beam_width_mm=7.3,
                                         beam_height_mm=4.0, profile=s4)

    before_choice, before = design()
    _, coupon_set = cal.shrinkage_coupons(s4)
    cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupon_set, _shrinkage_values(coupon_set)),
                            coupon_set=coupon_set)
    after_choice, after = design()
    assert not before_choice.calibrated and after_choice.calibrated
    need = np.array([3.0, 5.0])  # l0 - l1 per beam
    np.testing.assert_allclose(before.actuator_length_mm, need / (1 - before_choice.alpha))
    np.testing.assert_allclose(after.actuator_length_mm, need / (1 - after_choice.alpha))
    np.testing.assert_allclose(after.actuator_length_mm / before.actuator_length_mm,
                               (1 - 0.78) / (1 - 0.74), rtol=1e-5)


def test_bending_design_follows_the_new_theta(s4):
    from fourdmesh.pattern.actuate import actuate_bending

    def design():
        curve = cal.bending_curve(s4)
        pattern = actuate_bending(_two_beams("bending"), curve=list(curve.points),
                                  layer_height_mm=curve.layer_height_mm, beam_width_mm=7.3, beam_height_mm=4.0,
                                  profile=s4)
        return dict(curve.points), pattern

    before_curve, before = design()
    _, coupon_set = cal.bending_coupons(s4, copies=1)
    angles = {2: 9.0, 4: 18.0, 6: 30.0, 8: 40.0, 10: 50.0}
    items = [f"{c.id}={angles[c.spec.actuator_layers]}" for c in coupon_set.ordered()]
    cal.record_measurements(s4, "bending", cal.parse_assignments(coupon_set, items), coupon_set=coupon_set)
    after_curve, after = design()
    k_before, k_after = before.params["actuator_layers"], after.params["actuator_layers"]
    bend = np.radians([8.0, 12.0])
    np.testing.assert_allclose(before.actuator_length_mm, bend / before_curve[k_before])
    np.testing.assert_allclose(after.actuator_length_mm, bend / after_curve[k_after])
    assert after_curve[k_after] == pytest.approx(math.radians(angles[k_after]) / 36)


# -- the coupon G-code, read back ---------------------------------------------------------------


def _extrusions(path) -> list[dict]:
    """Every extruding move of a G-code file: ends, z, layer height and ;TYPE."""
    from fourdmesh.fabrication.tokens import parse_line

    out, x, y, z, height, kind = [], None, None, 0.0, None, None
    for line in path.read_text().splitlines():
        if line.startswith(";HEIGHT:"):
            height = float(line[8:])
        elif line.startswith(";TYPE:"):
            kind = line[6:]
        cmd = parse_line(line)
        if cmd is None or cmd.code not in ("G0", "G1"):
            continue
        nx, ny, z = cmd.params.get("X", x), cmd.params.get("Y", y), cmd.params.get("Z", z)
        if cmd.code == "G1" and cmd.params.get("E", 0) > 0 and ("X" in cmd.params or "Y" in cmd.params):
            out.append({"a": (x, y), "b": (nx, ny), "z": round(z, 4), "h": height, "kind": kind})
        x, y = nx, ny
    return out


def _in_rect(move, rect, margin=1.0) -> bool:
    x0, y0, x1, y1 = rect
    return all(x0 - margin <= px <= x1 + margin and y0 - margin <= py <= y1 + margin
               for px, py in (move["a"], move["b"]))


def _count_dots(moves) -> int:
    from scipy.cluster.hierarchy import fclusterdata

    mids = np.array([[(m["a"][0] + m["b"][0]) / 2, (m["a"][1] + m["b"][1]) / 2] for m in moves])
    if len(mids) < 2:
        return len(mids)
    return int(fclusterdata(mids, t=1.2, criterion="distance", method="single").max())


@pytest.fixture(scope="module")
def shrinkage_gcode(s4, tmp_path_factory):
    patterns, coupon_set = cal.shrinkage_coupons(s4, layer_heights=(0.15, 0.3), copies=2)
    path = tmp_path_factory.mktemp("coupons") / "shrinkage.gcode"
    _, shift = cal.write_coupons(path, patterns, coupon_set, s4)
    return path, coupon_set, shift


def test_shrinkage_gcode_dimensions_layers_and_rasters(s4, shrinkage_gcode):
    from fourdmesh.fabrication.safety import check_gcode_file

    path, coupon_set, shift = shrinkage_gcode
    check_gcode_file(path, s4)  # inside the build volume, temperatures within limits
    moves = _extrusions(path)
    half = s4.process.line_width_mm / 2
    for coupon in coupon_set.ordered():
        rect = cal.coupon_bed_rect(coupon_set, coupon.id, shift)
        mine = [m for m in moves if _in_rect(m, rect)]
        h, n = coupon.spec.layer_height_mm, coupon.spec.n_layers
        assert {m["h"] for m in mine} == {h}
        zs = sorted({m["z"] for m in mine})
        assert zs == pytest.approx([h * (i + 1) for i in range(n + 1)])  # n body layers + the dots
        body = [m for m in mine if m["z"] <= n * h + 1e-6]
        pts = np.array([m["a"] for m in body] + [m["b"] for m in body])
        assert pts[:, 0].min() - half == pytest.approx(rect[0], abs=0.01)
        assert pts[:, 0].max() + half == pytest.approx(rect[2], abs=0.01)
        assert pts[:, 1].min() - half == pytest.approx(rect[1], abs=0.01)
        assert pts[:, 1].max() + half == pytest.approx(rect[3], abs=0.01)
        _check_rasters(body, rect, coupon_set.passive_end_mm, {"actuator": "x", "passive": "y"})
        dots = [m for m in mine if m["z"] > n * h + 1e-6]
        assert _count_dots(dots) == coupon.spec.number
        assert all(m["kind"] == "passive" for m in dots)


def _check_rasters(moves, rect, passive_mm, direction: dict) -> None:
    """Raster lines (the long moves) of each kind run along their axis, in their block."""
    seen = set()
    for m in moves:
        dx, dy = m["b"][0] - m["a"][0], m["b"][1] - m["a"][1]
        if math.hypot(dx, dy) < 2.0:
            continue  # links between raster lines
        seen.add(m["kind"])
        axis = direction[m["kind"]]
        assert abs(dy if axis == "x" else dx) < 1e-6, m
        mid_x = (m["a"][0] + m["b"][0]) / 2
        in_middle = rect[0] + passive_mm < mid_x < rect[2] - passive_mm
        assert in_middle == (m["kind"] in ("actuator", "constraint")), m
    assert seen == set(direction)


def test_bending_gcode_puts_constraint_layers_on_top(s4, tmp_path):
    patterns, coupon_set = cal.bending_coupons(s4, actuator_layers=(3, 8), copies=1)
    path = tmp_path / "bending.gcode"
    _, shift = cal.write_coupons(path, patterns, coupon_set, s4)
    moves = _extrusions(path)
    for coupon in coupon_set.ordered():
        rect = cal.coupon_bed_rect(coupon_set, coupon.id, shift)
        k, n, h = coupon.spec.actuator_layers, coupon.spec.n_layers, coupon.spec.layer_height_mm
        mine = [m for m in moves if _in_rect(m, rect) and m["z"] <= n * h + 1e-6]
        act_z = {m["z"] for m in mine if m["kind"] == "actuator"}
        con_z = {m["z"] for m in mine if m["kind"] == "constraint"}
        assert sorted(act_z) == pytest.approx([h * (i + 1) for i in range(k)])
        assert sorted(con_z) == pytest.approx([h * (i + 1) for i in range(k, n)])
        _check_rasters(mine, rect, coupon_set.passive_end_mm, {"actuator": "x", "passive": "y", "constraint": "y"})


def test_coupon_verb_writes_gcode_and_remembers_the_set(tmp_path, data_dir, capsys):
    from fourdmesh import cli

    out = tmp_path / "c.gcode"
    assert cli.main(["calibrate", "shrinkage", "--layer-heights", "0.2,0.3", "--copies", "1", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "front [ C1  ]" in text and "C2 (0.3 mm layers, copy 1; 1+1 dots" in text
    assert out.read_text().count(";LAYER_CHANGE") == 21 + 14
    stored = cal.load_calibration(data_dir / "calibration" / "stacker_s4-pla.yaml")
    assert [s.measured for s in stored.sessions] == [None]
    assert cli.main(["calibrate", "record", "shrinkage", "C1=52", "C2=54"]) == 0
    assert "printed, not yet measured" in capsys.readouterr().out
    stored = cal.load_calibration(data_dir / "calibration" / "stacker_s4-pla.yaml")
    assert len(stored.sessions) == 1 and stored.sessions[0].measurements["C2"].final_length_mm == 54
    assert cli.main(["calibrate", "shrinkage", "--layer-heights", "0.2,x", "-o", str(out)]) == 2
    assert capsys.readouterr().err.count("\n") == 1


def test_coupons_print_straight_away_with_port(tmp_path, fake_printer_factory):
    printer = fake_printer_factory()
    env_dir = tmp_path / "data"
    import os

    env = dict(os.environ, FOURDMESH_DATA_DIR=str(env_dir), FOURDMESH_STATE_DIR=str(tmp_path / "state"))
    r = subprocess.run([sys.executable, "-m", "fourdmesh", "calibrate", "bending", "--actuator-layers", "4,8",
                        "--copies", "1", "--port", printer.port], capture_output=True, text=True, timeout=120,
                       env=env)
    assert r.returncode == 0, r.stderr
    assert "done" in r.stdout + r.stderr
    gcode = tmp_path / "state" / "calibration-bending-coupons.gcode"
    from fourdmesh.fabrication.tokens import strip_comment

    sent = [strip_comment(line) for line in gcode.read_text().splitlines() if strip_comment(line)]
    ran = [entry for entry in printer.log() if entry["n"] is not None]
    # Every line of the coupon program ran exactly once, in order, and the nozzle reached the top.
    assert [entry["n"] for entry in ran] == list(range(1, len(sent) + 1))
    assert [entry["cmd"] for entry in ran] == sent
    layer_tops = [entry["pos"]["z"] for entry in ran if entry["cmd"].startswith("G1") and " E" in entry["cmd"]]
    assert max(layer_tops) == pytest.approx(21 * 0.2)
    assert cal.record_target(load_profile("stacker_s4"), "bending", path=env_dir / "calibration" /
                             "stacker_s4-pla.yaml").description.endswith("(session 1: printed, not yet measured)")


def test_coupons_not_written_when_the_calibration_file_is_broken(tmp_path, capsys):
    """A coupon set the calibration cannot record would be unmeasurable: no G-code before the file is checked."""
    from fourdmesh import cli

    broken = tmp_path / "broken.yaml"
    broken.write_text("name: [unclosed\n")
    out = tmp_path / "coupons.gcode"
    assert cli.main(["calibrate", "shrinkage", "--calibration", str(broken), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"fourdmesh: {broken}") and "YAML" in err
    assert not out.exists() and {p.name for p in tmp_path.iterdir()} - {"data"} == {"broken.yaml"}


@pytest.mark.parametrize("where", ["under_a_file", "a_folder"])
def test_unwritable_coupon_output_is_one_line(tmp_path, capsys, where):
    from fourdmesh import cli

    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    (tmp_path / "a_folder").mkdir()
    target = blocker / "c.gcode" if where == "under_a_file" else tmp_path / "a_folder"
    assert cli.main(["calibrate", "shrinkage", "-o", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"fourdmesh: {target}: cannot write it")
    assert ("is a file, not a folder" in err) == (where == "under_a_file")
    assert {p.name for p in tmp_path.iterdir()} - {"data"} == {"a_file", "a_folder"}
    assert not list((tmp_path / "a_folder").iterdir())
