"""fourdmesh.overlap.Background: a stage in a forked child, or in the caller where that is not safe."""

from __future__ import annotations

import os
import sys
import threading
import time

import pytest

from fourdmesh.overlap import Background

needs_fork = pytest.mark.skipif(not sys.platform.startswith("linux") or len(os.sched_getaffinity(0)) < 2,
                                reason="forking is off here (not Linux, or one core)")


@pytest.fixture(autouse=True)
def only_this_tests_threads(monkeypatch):
    """Threads the test runner had before the test (an xdist worker's) do not count: only the ones a
    test starts should stop Background from forking, as in fourdmesh's own single-threaded design."""
    from fourdmesh import overlap

    real, before = threading.active_count, threading.active_count()
    monkeypatch.setattr(overlap.threading, "active_count", lambda: real() - before + 1)


def _pid_and(x):
    return os.getpid(), x * 2


def _boom(text):
    raise ValueError(f"bad {text}")


def _die_in_child(parent_pid):
    if os.getpid() != parent_pid:
        os._exit(3)  # a child that ends without an answer
    return "computed in the caller"


def _unpicklable():
    return lambda: None


@needs_fork
def test_the_child_computes_it_and_the_caller_gets_the_value():
    job = Background(_pid_and, 21)
    assert job.forked
    pid, value = job.result()
    assert value == 42 and pid != os.getpid() and job.answered


@needs_fork
def test_an_exception_in_the_child_is_raised_by_result():
    job = Background(_boom, "input")
    with pytest.raises(ValueError, match="bad input"):
        job.result()


@needs_fork
def test_a_child_that_dies_or_cannot_answer_is_replaced_by_the_call_in_the_caller():
    job = Background(_die_in_child, os.getpid())
    assert job.result() == "computed in the caller" and not job.answered
    assert callable(Background(_unpicklable).result())


@needs_fork
def test_cancel_stops_the_child_at_once_and_reaps_it():
    job = Background(time.sleep, 30)
    pid = job._pid
    t = time.perf_counter()
    job.cancel()
    assert time.perf_counter() - t < 5
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)  # already reaped: no zombie left


@needs_fork
def test_leaving_a_with_block_on_an_error_cancels_the_child():
    with pytest.raises(RuntimeError):
        with Background(time.sleep, 30) as job:
            pid = job._pid
            raise RuntimeError("the caller failed")
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)


def test_no_fork_when_told_or_when_other_threads_run(monkeypatch):
    monkeypatch.setenv("FOURDMESH_NO_FORK", "1")
    job = Background(_pid_and, 1)
    assert not job.forked and job.result() == (os.getpid(), 2)
    monkeypatch.delenv("FOURDMESH_NO_FORK")
    stop = threading.Event()
    other = threading.Thread(target=stop.wait)
    other.start()
    try:
        job = Background(_pid_and, 2)
        assert not job.forked and job.result() == (os.getpid(), 4)
    finally:
        stop.set()
        other.join()


def test_result_is_collected_once():
    job = Background(_pid_and, 3)
    job.result()
    with pytest.raises(RuntimeError):
        job.result()


class _Interrupted(Exception):
    pass


@needs_fork
def test_an_interrupt_while_waiting_stops_and_reaps_the_child():
    import signal

    def interrupt(*_):
        raise _Interrupted

    old = signal.signal(signal.SIGALRM, interrupt)
    try:
        job = Background(time.sleep, 30)
        pid = job._pid
        signal.setitimer(signal.ITIMER_REAL, 0.3)
        t = time.perf_counter()
        with pytest.raises(_Interrupted):
            job.result()
        assert time.perf_counter() - t < 5
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)
    with pytest.raises(ChildProcessError):
        os.waitpid(pid, os.WNOHANG)


_ORPHAN = """
import sys, time
from fourdmesh.overlap import Background
job = Background(time.sleep, 60)
print(job._pid, flush=True)
time.sleep(60)
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@needs_fork
@pytest.mark.parametrize("sig", ["SIGKILL", "SIGTERM"])
def test_the_child_dies_with_its_parent(sig):
    """Review finding: a parent killed (not Ctrl-C) left its child running as an orphan."""
    import signal
    import subprocess
    import sys

    parent = subprocess.Popen([sys.executable, "-c", _ORPHAN], stdout=subprocess.PIPE, text=True)
    child = int(parent.stdout.readline())
    assert _alive(child)
    parent.send_signal(getattr(signal, sig))
    parent.wait(10)
    deadline = time.monotonic() + 5
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child)


_BUFFERED = """
import os, sys
from fourdmesh.overlap import Background
def speak():
    sys.stdout.write("child;")
    sys.stdout.flush()
    return os.getpid()
sys.stdout.write("before the fork;")  # still in the buffer: stdout is a file
job = Background(speak)
assert job.forked and job.result() != os.getpid()
"""


@needs_fork
def test_text_buffered_before_the_fork_is_written_once(tmp_path):
    import subprocess
    import sys

    out = tmp_path / "out.txt"
    with open(out, "w") as fh:
        subprocess.run([sys.executable, "-c", _BUFFERED], stdout=fh, check=True, timeout=60)
    assert out.read_text() == "before the fork;child;"
