"""Shared fixtures. `fake_printer_factory` starts `python -m fake_printer` as a real process on a
real pty (or TCP socket) so that printer-side tests talk to it exactly as to a printer."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]


@pytest.hookimpl(optionalhook=True)  # xdist's hook: without xdist (-p no:xdist) it is not an error
def pytest_xdist_auto_num_workers(config):
    """``-n auto`` (the README's command): a worker per core and as many again, up to 4 more.

    Much of the suite waits rather than computes -- on a serial link, on a simulated printer's
    scaled clock, on a child process -- and a waiting worker leaves its core idle: on 2 cores
    4 workers run the suite in ~20 % less time than 2. PYTEST_XDIST_AUTO_NUM_WORKERS still wins.
    """
    if os.environ.get("PYTEST_XDIST_AUTO_NUM_WORKERS"):
        return None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return cores + min(cores, 4)


class FakePrinterProcess:
    """A running `python -m fake_printer`; `.port` is what to open with pyserial."""

    def __init__(self, tmp_dir: Path, index: int, options: dict):
        options = dict(options)
        use_tcp = options.pop("tcp", False)
        self.log_path = Path(options.pop("log", tmp_dir / f"fake_printer_{index}.log.jsonl"))
        self.stats_path = Path(options.pop("stats", tmp_dir / f"fake_printer_{index}.stats.json"))
        argv = [sys.executable, "-m", "fake_printer"]
        argv += ["--tcp", str(0 if use_tcp is True else int(use_tcp))] if use_tcp else ["--pty"]
        argv += ["--log", str(self.log_path), "--stats", str(self.stats_path)]
        argv += _option_args(options)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
        self.argv = argv
        self.proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env, cwd=REPO_ROOT)
        self.port = self._first_line(timeout_s=15.0)

    def _first_line(self, timeout_s: float) -> str:
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        line = self.proc.stdout.readline().decode().strip() if ready else ""
        if not line:
            self.stop()
            err = self.proc.stderr.read().decode(errors="replace")[-2000:]
            raise RuntimeError(f"fake_printer did not start ({' '.join(self.argv)}): {err}")
        return line

    def running(self) -> bool:
        return self.proc.poll() is None

    def stats(self, timeout_s: float = 3.0) -> dict:
        """Current counters: asks a running printer for a fresh write (SIGUSR1) and waits for it."""
        if self.running():
            before = self._read_stats().get("seq", 0)
            self.proc.send_signal(signal.SIGUSR1)
            deadline = time.monotonic() + timeout_s
            while time.monotonic() < deadline and self.running():
                data = self._read_stats()
                if data.get("seq", 0) > before:
                    return data
                time.sleep(0.02)
        return self._read_stats()

    def _read_stats(self) -> dict:
        try:
            return json.loads(self.stats_path.read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def log(self) -> list[dict]:
        if not self.log_path.exists():
            return []
        return [json.loads(line) for line in self.log_path.read_text().splitlines() if line.strip()]

    def stop(self, timeout_s: float = 5.0) -> int:
        if self.running():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for stream in (self.proc.stdout, self.proc.stderr):
            if stream and not stream.closed:
                stream.close()
        return self.proc.returncode


def _option_args(options: dict) -> list[str]:
    """fake_printer_factory(time_scale=0.5, advanced_ok=True) -> --time-scale 0.5 --advanced-ok"""
    argv = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            argv.append(flag)
        elif isinstance(value, (tuple, list)):
            argv += [flag, ",".join(str(v) for v in value)]  # build_volume=(300, 300, 400)
        elif value is not None and value is not False:
            argv += [flag, str(value)]
    return argv


@pytest.fixture
def fake_printer_factory(tmp_path):
    """Start simulated printers: `printer = fake_printer_factory(advanced_ok=True, baud=115200)`.

    Options are the CLI options of `python -m fake_printer` with underscores; `tcp=True` serves
    on a free TCP port (then `.port` is the socket:// URL). All are stopped at teardown."""
    started: list[FakePrinterProcess] = []

    def start(**options) -> FakePrinterProcess:
        printer = FakePrinterProcess(tmp_path, len(started), options)
        started.append(printer)
        return printer

    yield start
    for printer in started:
        printer.stop()


@pytest.fixture(autouse=True)
def _hermetic_user_folders(tmp_path_factory, monkeypatch):
    """Every test (and every process it starts) gets its own config, data and state folders,
    so the suite never reads a developer's own profiles or writes into their calibrations."""
    home = tmp_path_factory.mktemp("user")
    for name in ("CONFIG", "DATA", "STATE"):
        monkeypatch.setenv(f"FOURDMESH_{name}_DIR", str(home / name.lower()))
    monkeypatch.delenv("FOURDMESH_CALIBRATION", raising=False)
