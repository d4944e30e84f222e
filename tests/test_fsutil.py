"""Atomic writes: a reader sees the old file or the new one, never half of one."""

from __future__ import annotations

import os
import stat

import pytest

from fourdmesh.fsutil import atomic_writer, write_text_atomic


def test_replaces_whole_file_with_umask_mode(tmp_path):
    path = tmp_path / "out" / "pattern.gcode"
    write_text_atomic(path, "G28\n")
    write_text_atomic(path, "G1 X1\n")
    assert path.read_text() == "G1 X1\n"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~mask
    assert [p.name for p in path.parent.iterdir()] == ["pattern.gcode"]


def test_failure_keeps_old_content_and_leaves_no_temp(tmp_path):
    path = tmp_path / "report.txt"
    path.write_text("old\n")
    with pytest.raises(RuntimeError):
        with atomic_writer(path) as fh:
            fh.write("half of the new")
            raise RuntimeError("disk full")
    assert path.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["report.txt"]
