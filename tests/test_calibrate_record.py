"""`calibrate record` keeps every accepted value: real processes, real signals, the file read back.

Each test drives `python -m fourdmesh calibrate record` through a pipe, waits until a value is
acknowledged on the process's stdout ("stored: C4 ..."), then ends the process the way a user
or a crash would, and reads the calibration file as the next run does.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time

import pytest
import yaml

from fourdmesh import calibration as cal
from fourdmesh.errors import ProfileError
from fourdmesh.profile import load_profile

LAYERS = (0.1, 0.2, 0.3)
ALPHA = {0.1: 0.74, 0.2: 0.82, 0.3: 0.88}


@pytest.fixture(scope="module")
def s4():
    return load_profile("stacker_s4")


@pytest.fixture
def data_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("FOURDMESH_DATA_DIR", str(tmp_path / "data"))
    monkeypatch.delenv(cal.ENV_CALIBRATION, raising=False)
    return tmp_path / "data"


@pytest.fixture
def coupons(s4, data_dir):
    """Six coupons made (as by `calibrate shrinkage`), not yet measured."""
    _, coupon_set = cal.shrinkage_coupons(s4, layer_heights=LAYERS, copies=2)
    cal.add_coupon_session(s4, coupon_set)
    return coupon_set


def cal_file(data_dir):
    return data_dir / "calibration" / "stacker_s4-pla.yaml"


def typed(coupon_set, cid: str, spread: float = 0.0) -> str:
    c = coupon_set.coupon(cid)
    return f"{2 * c.passive_end_mm + (ALPHA[c.spec.layer_height_mm] + spread) * c.actuator_length_mm:.2f}"


def stored(data_dir, session: int = 0) -> dict[str, float]:
    s = cal.load_calibration(cal_file(data_dir)).sessions[session]
    return {cid: m.final_length_mm for cid, m in s.measurements.items()}


class Prompt:
    """A running `calibrate record shrinkage`, its stdout collected as it comes."""

    def __init__(self, data_dir, *args: str):
        env = {**os.environ, "FOURDMESH_DATA_DIR": str(data_dir)}
        env.pop(cal.ENV_CALIBRATION, None)
        self.proc = subprocess.Popen([sys.executable, "-m", "fourdmesh", "calibrate", "record", "shrinkage", *args],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
        self.out = b""
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while chunk := self.proc.stdout.read1(4096):
            self.out += chunk

    @property
    def text(self) -> str:
        return self.out.decode()

    def wait_for(self, needle: str, count: int = 1, timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while self.text.count(needle) < count:
            assert self.proc.poll() is None or self._reader.is_alive(), f"exited without {needle!r}:\n{self.text}"
            assert time.monotonic() < deadline, f"no {needle!r} within {timeout} s:\n{self.text}"
            time.sleep(0.02)

    def answer(self, text: str, ack: str) -> None:
        before = self.text.count(ack)
        self.proc.stdin.write(f"{text}\n".encode())
        self.proc.stdin.flush()
        self.wait_for(ack, before + 1)

    def finish(self, timeout: float = 30) -> tuple[int, str, str]:
        rc = self.proc.wait(timeout)
        self._reader.join(5)
        return rc, self.text, self.proc.stderr.read().decode()


def four_values(prompt: Prompt, coupon_set) -> dict[str, float]:
    values = {cid: typed(coupon_set, cid) for cid in ("C1", "C2", "C3", "C4")}
    for cid, value in values.items():
        prompt.answer(value, f"stored: {cid} ")  # acknowledged only once it is in the file
    return {cid: float(v) for cid, v in values.items()}


def test_ctrl_d_after_four_values_keeps_the_four(coupons, data_dir):
    prompt = Prompt(data_dir)
    want = four_values(prompt, coupons)
    prompt.proc.stdin.close()  # Ctrl-D / a closed pipe
    rc, out, err = prompt.finish()
    assert rc == 0, err
    assert stored(data_dir) == want
    assert "input ended at C5: kept 4 values typed now (C1..C4)" in out
    assert "session 1 is open: 4 of 6 coupons measured; still missing C5, C6" in out
    assert "run `fourdmesh calibrate record shrinkage` again" in out


def test_sigint_after_four_values_keeps_the_four(coupons, data_dir):
    prompt = Prompt(data_dir)
    want = four_values(prompt, coupons)
    prompt.proc.send_signal(signal.SIGINT)
    rc, out, err = prompt.finish()
    assert rc == 130 and "Traceback" not in err, err
    assert stored(data_dir) == want
    assert "interrupted (Ctrl-C): kept 4 values typed now (C1..C4)" in out and "still missing C5, C6" in out


@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGHUP])
def test_killed_or_hung_up_after_four_values_keeps_the_four_and_no_bad_value(coupons, data_dir, sig):
    prompt = Prompt(data_dir)
    want = four_values(prompt, coupons)
    prompt.answer("70", "not stored:")  # longer than printed: refused, and must stay out of the file
    prompt.answer("abc", "not stored:")
    prompt.proc.send_signal(sig)
    rc, _out, _err = prompt.finish()
    assert rc == -sig
    assert stored(data_dir) == want
    folder = cal_file(data_dir).parent
    assert [p.name for p in folder.iterdir()] == [cal_file(data_dir).name]  # no temporary left behind


def test_rerunning_asks_only_for_the_rest_then_measuring_again_is_a_new_session(s4, coupons, data_dir):
    first = Prompt(data_dir)
    want = four_values(first, coupons)
    first.proc.send_signal(signal.SIGKILL)
    first.finish()

    rest = {"C5": typed(coupons, "C5"), "C6": typed(coupons, "C6")}
    second = Prompt(data_dir)
    for cid, value in rest.items():
        second.answer(value, f"stored: {cid} ")
    second.proc.stdin.close()
    rc, out, err = second.finish()
    assert rc == 0, err
    assert "session 1 is open: 4 of 6 coupons measured; still missing C5, C6; asking for the rest" in out
    asked = [line.split(" ", 1)[0] for line in out.splitlines() if "final length in mm" in line]
    assert asked == ["C5", "C6"]
    assert "session 1 is complete: 6 of 6 coupons measured" in out
    assert stored(data_dir) == {**want, **{k: float(v) for k, v in rest.items()}}
    assert cal.load_calibration(cal_file(data_dir)).sessions[0].status == "complete"

    # Measuring a complete set again appends a session; two values typed there do not replace the curve.
    third = Prompt(data_dir)
    third.answer(typed(coupons, "C1", 0.05), "stored: C1 ")
    third.answer("", "stored: C2 skipped")
    third.proc.stdin.close()
    rc, out, err = third.finish()
    assert rc == 0, err
    assert "measuring again makes a new session" in out and "session 2 is open" in out
    sessions = cal.load_calibration(cal_file(data_dir)).sessions
    assert [s.status for s in sessions] == ["complete", "open"] and sessions[1].skipped == ["C2"]
    assert stored(data_dir, 0) == {**want, **{k: float(v) for k, v in rest.items()}}
    choice = cal.shrinkage_choice(s4)
    assert "session 1," in choice.source and choice.alpha == pytest.approx(ALPHA[0.1], abs=1e-3)
    assert any("session 2 is open" in w and "not used until it is complete" in w for w in choice.warnings)


def test_an_open_session_alone_is_used_and_said_to_be_open(s4, coupons):
    cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupons, ["C1=50", "C3=52"]),
                            coupon_set=coupons)
    choice = cal.shrinkage_choice(s4)
    assert choice.calibrated and "OPEN, 2 of 6 coupons" in choice.source
    assert any("session 1 is open" in w for w in choice.warnings)
    report = cal.calibration_report(s4)
    assert "session 1: shrinkage, open," in report and "still missing C2, C4..C6" in report


def test_two_recordings_at_once_merge_and_never_overwrite(coupons, data_dir):
    """Two terminals on the same open session: each value lands once; a coupon stored by one is refused by the other."""
    a, b = Prompt(data_dir), Prompt(data_dir)
    for p in (a, b):  # both have read the file and ask for C1 before either stores anything
        p.wait_for("C1 (")
    a.answer(typed(coupons, "C1"), "stored: C1 ")
    b.answer(typed(coupons, "C1", 0.01), "not stored: C1: already stored in session 1")
    b.wait_for("C2 (")  # b moved on to the next coupon
    b.answer(typed(coupons, "C2"), "stored: C2 ")
    a.answer(typed(coupons, "C2", 0.01), "not stored: C2: already stored in session 1")
    a.answer(typed(coupons, "C3"), "stored: C3 ")
    for p in (a, b):
        p.proc.stdin.close()
        assert p.finish()[0] == 0
    assert stored(data_dir) == {cid: float(typed(coupons, cid)) for cid in ("C1", "C2", "C3")}


def test_a_format_1_file_reads_and_continues(s4, coupons, data_dir):
    """Files written before sessions had a status: a full session is complete, a half one open."""
    full = cal.parse_assignments(coupons, [f"{c}={typed(coupons, c)}" for c in coupons.coupons])
    cal.record_measurements(s4, "shrinkage", full, coupon_set=coupons)
    cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupons, ["C1=50"]), coupon_set=coupons)
    data = yaml.safe_load(cal_file(data_dir).read_text())
    data["format"] = 1
    for s in data["sessions"]:
        del s["status"], s["skipped"]
    cal_file(data_dir).write_text(yaml.safe_dump(data))

    sessions = cal.load_calibration(cal_file(data_dir)).sessions
    assert [s.status for s in sessions] == ["complete", "open"]
    target = cal.record_target(s4, "shrinkage")
    assert target.session_number == 2 and [c.id for c in target.to_ask()] == ["C2", "C3", "C4", "C5", "C6"]
    cal.Recorder.for_target(s4, "shrinkage", target).store("C2", cal.parse_measurement(coupons.coupon("C2"), "51"))
    again = yaml.safe_load(cal_file(data_dir).read_text())
    assert again["format"] == 2 and [s["status"] for s in again["sessions"]] == ["complete", "open"]
    assert again["sessions"][1]["measurements"] == {"C1": {"final_length_mm": 50.0}, "C2": {"final_length_mm": 51.0}}


@pytest.mark.parametrize("edit, expect", [
    (lambda s: s.update(status="complete"), "field 'sessions.0.status': complete, but C2, C4..C6 neither measured nor skipped"),
    (lambda s: s.update(skipped=["C1"]), "field 'sessions.0.skipped': C1 is measured"),
    (lambda s: s.update(skipped=["C9"]), "field 'sessions.0.skipped': C9 is no coupon of coupon_set"),
])
def test_an_inconsistent_session_is_one_clear_line(s4, coupons, data_dir, edit, expect):
    cal.record_measurements(s4, "shrinkage", cal.parse_assignments(coupons, ["C1=50", "C3=52"]),
                            coupon_set=coupons)
    data = yaml.safe_load(cal_file(data_dir).read_text())
    edit(data["sessions"][0])
    cal_file(data_dir).write_text(yaml.safe_dump(data))
    with pytest.raises(ProfileError) as err:
        cal.load_calibration(cal_file(data_dir))
    assert expect in str(err.value) and "\n" not in str(err.value)
