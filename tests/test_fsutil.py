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


def test_user_folders_follow_the_override_then_the_platform(tmp_path, monkeypatch):
    from fourdmesh import fsutil

    for env in ("FOURDMESH_CONFIG_DIR", "FOURDMESH_DATA_DIR", "FOURDMESH_STATE_DIR"):
        monkeypatch.delenv(env, raising=False)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    monkeypatch.setenv("XDG_STATE_HOME", str(tmp_path / "state"))
    if os.name == "posix" and os.uname().sysname == "Linux":
        assert fsutil.config_dir() == tmp_path / "cfg" / "fourdmesh"
        assert fsutil.data_dir() == tmp_path / "data" / "fourdmesh"
        assert fsutil.state_dir() == tmp_path / "state" / "fourdmesh"
    monkeypatch.setenv("FOURDMESH_STATE_DIR", str(tmp_path / "mine"))
    assert fsutil.state_dir() == tmp_path / "mine"


@pytest.mark.parametrize("where", ["under_a_file", "onto_a_folder"])
def test_an_unwritable_place_is_one_user_error_that_is_also_an_oserror(tmp_path, where):
    from fourdmesh.errors import OutputError, UserError

    blocker = tmp_path / "thing"
    if where == "under_a_file":
        blocker.write_text("a file, not a folder\n")
        target = blocker / "sub" / "out.txt"
    else:
        blocker.mkdir()
        (blocker / "inside").write_text("keep\n")
        target = blocker  # os.replace cannot put a file over a non-empty folder
    with pytest.raises(OutputError) as err:
        write_text_atomic(target, "new\n")
    assert isinstance(err.value, UserError) and isinstance(err.value, OSError)
    assert str(target) in str(err.value) and "\n" not in str(err.value)
    leftovers = sorted(p.name for p in tmp_path.rglob("*"))
    assert not [n for n in leftovers if n.endswith(".tmp")]  # no half-written temporary left
