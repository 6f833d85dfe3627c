"""Atomic outputs: complete file or nothing; existing outputs survive failures."""

from __future__ import annotations

import pytest

from lcest.atomic import atomic_directory, atomic_open, check_output_path
from lcest.errors import OutputError


def test_atomic_open_writes_complete_file(tmp_path):
    target = tmp_path / "out.csv"
    with atomic_open(target) as handle:
        handle.write("a,b\n")
    assert target.read_text() == "a,b\n"
    assert list(tmp_path.iterdir()) == [target]


def test_failure_leaves_existing_output_untouched(tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("old\n")
    with pytest.raises(RuntimeError), atomic_open(target) as handle:
        handle.write("half")
        raise RuntimeError("boom")
    assert target.read_text() == "old\n"
    assert list(tmp_path.iterdir()) == [target]


def test_keyboard_interrupt_leaves_nothing(tmp_path):
    target = tmp_path / "out.json"
    with pytest.raises(KeyboardInterrupt), atomic_open(target) as handle:
        handle.write("{")
        raise KeyboardInterrupt
    assert list(tmp_path.iterdir()) == []


def test_missing_folder_and_input_overwrite_refused(tmp_path):
    with pytest.raises(OutputError, match="does not exist"):
        check_output_path(tmp_path / "nope" / "out.csv")
    log = tmp_path / "log.csv"
    log.write_text("time,a\n0,1\n")
    with pytest.raises(OutputError, match="one of the input logs"):
        check_output_path(log, inputs=(str(log),))
    with pytest.raises(OutputError, match="is a directory"):
        check_output_path(tmp_path)


def test_atomic_directory_replaces_only_when_complete(tmp_path):
    target = tmp_path / "report"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(RuntimeError), atomic_directory(target) as work:
        (work / "new.txt").write_text("new")
        raise RuntimeError
    assert [p.name for p in target.iterdir()] == ["old.txt"]
    with atomic_directory(target) as work:
        (work / "new.txt").write_text("new")
    assert [p.name for p in target.iterdir()] == ["new.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def test_outputs_get_umask_permissions_not_private(tmp_path):
    import os

    mask = os.umask(0o022)
    try:
        target = tmp_path / "shared.csv"
        with atomic_open(target) as handle:
            handle.write("x\n")
        assert target.stat().st_mode & 0o777 == 0o644
    finally:
        os.umask(mask)
