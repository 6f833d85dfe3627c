"""Atomic outputs: complete file or nothing; existing outputs survive failures."""

from __future__ import annotations

import pytest

from lcest.atomic import (
    atomic_directory,
    atomic_open,
    atomic_outputs,
    atomic_path,
    check_output_path,
)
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


def _interrupt_right_after(monkeypatch, name):
    """Make ``os.<name>`` (mkdir, open: what creates a temporary, in tempfile as in lcest) raise
    KeyboardInterrupt right after it returns, as a SIGINT landing there would."""
    import os

    real = getattr(os, name)

    def created_then_interrupted(*args, **kwargs):
        result = real(*args, **kwargs)
        if name == "open":
            os.close(result)
        raise KeyboardInterrupt

    monkeypatch.setattr(os, name, created_then_interrupted)


@pytest.mark.parametrize("which", ["open", "path", "directory"])
def test_an_interrupt_right_after_the_temporary_appears_leaves_nothing(tmp_path, monkeypatch,
                                                                       which):
    # the window that made tests/cli/test_interrupt.py flaky: the temporary existed before its
    # removal was registered
    target = tmp_path / ("report" if which == "directory" else "out.bag")
    writer = {"open": atomic_open, "path": atomic_path, "directory": atomic_directory}[which]
    _interrupt_right_after(monkeypatch, "open" if which == "open" else "mkdir")
    with pytest.raises(KeyboardInterrupt), writer(target):
        pytest.fail("the block must not run")
    monkeypatch.undo()
    assert list(tmp_path.iterdir()) == []


def test_outputs_of_a_set_appear_together_or_not_at_all(tmp_path):
    first, report = tmp_path / "out.json", tmp_path / "report"
    first.write_text("old\n")
    with pytest.raises(KeyboardInterrupt), atomic_outputs():
        with atomic_open(first) as handle:
            handle.write("new\n")
        assert first.read_text() == "old\n"  # staged, not yet in place
        with atomic_directory(report) as folder:
            (folder / "report.json").write_text("{}")
            raise KeyboardInterrupt
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    assert first.read_text() == "old\n"
    with atomic_outputs() as outputs:
        with atomic_open(first) as handle:
            handle.write("new\n")
        assert outputs.staged(first).read_text() == "new\n"  # readable where it is staged
        assert outputs.staged(first) != first
        with atomic_directory(report) as folder:
            (folder / "report.json").write_text("{}")
    assert first.read_text() == "new\n" and (report / "report.json").read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json", "report"]


def test_an_interrupt_during_the_renames_waits_until_all_are_in_place(tmp_path, monkeypatch):
    import signal

    import lcest.atomic

    real = lcest.atomic._swap_into_place
    calls = []

    def swap_with_a_signal(new, target):
        if not calls:
            signal.raise_signal(signal.SIGINT)  # Ctrl-C between the first and second rename
        calls.append(target)
        real(new, target)

    monkeypatch.setattr(lcest.atomic, "_swap_into_place", swap_with_a_signal)
    names = ["a.json", "b.json"]
    with pytest.raises(KeyboardInterrupt), atomic_outputs():
        for name in names:
            with atomic_open(tmp_path / name) as handle:
                handle.write(name)
    assert len(calls) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == names
    assert all((tmp_path / name).read_text() == name for name in names)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
