"""overlap.paused_gc: the collector off for a design's stages in the main thread, then as it was."""

from __future__ import annotations

import gc
import threading

import pytest

from fourdmesh.overlap import paused_gc


def test_paused_gc_pauses_the_collector_in_the_main_thread_only_and_restores_it():
    assert gc.isenabled()
    with paused_gc():
        assert not gc.isenabled()
        with paused_gc():  # nested (a design in pieces): still off, and off again after
            assert not gc.isenabled()
        assert not gc.isenabled()
    assert gc.isenabled()
    with pytest.raises(RuntimeError):
        with paused_gc():
            raise RuntimeError("a stage failed")
    assert gc.isenabled()
    seen = []

    def worker():
        with paused_gc():
            seen.append(gc.isenabled())

    t = threading.Thread(target=worker)
    t.start()
    t.join()
    assert seen == [True] and gc.isenabled()


def _blas_threads():
    from threadpoolctl import threadpool_info

    import scipy.sparse.linalg  # noqa: F401  (scipy's own OpenBLAS copy is loaded with it)

    return sorted(p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas")


def test_a_design_runs_on_one_blas_thread_in_the_main_thread_and_leaves_threads_alone(monkeypatch):
    from threadpoolctl import threadpool_limits

    from fourdmesh import design
    from fourdmesh.design import DesignOptions, run_design
    from fourdmesh.mesh import samples
    from fourdmesh.overlap import design_quiet
    from fourdmesh.profile import load_profile

    with threadpool_limits(limits=2, user_api="blas"):  # what a 2-core machine starts with
        before = _blas_threads()
        assert before and max(before) == 2
        seen, actuate = [], design.actuate_with_calibration

        def spy(*args, **kw):  # a stage in the middle of the design
            seen.append((_blas_threads(), gc.isenabled()))
            return actuate(*args, **kw)

        monkeypatch.setattr(design, "actuate_with_calibration", spy)
        monkeypatch.setenv("FOURDMESH_NO_FORK", "1")
        run_design(samples.spherical_cap(60.0, 0.7, 8), DesignOptions(allow_infeasible=True, simulate=False),
                   load_profile("stacker_s4"))
        assert seen and all(max(threads) == 1 and not enabled for threads, enabled in seen), seen
        assert _blas_threads() == before and gc.isenabled()
        inside = []

        def worker():  # the TUI's designs run in threads: the process's settings are left as they are
            with design_quiet():
                inside.append((_blas_threads(), gc.isenabled()))

        t = threading.Thread(target=worker)
        t.start()
        t.join()
        assert inside == [(before, True)]
