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
