"""Every output file goes through a temporary file and a rename.

For each command that writes (convert CSV, estimate -o JSON, simulate logs of every format, plot
figures, calibrate YAML once it exists): the output is complete on success with no temporary
left; an interrupt or failure at the last moment (the rename) leaves no partial or temporary file
and an existing output untouched; the input log is never overwritten; a missing or unwritable
output folder is a one-line error before any work is done.
"""

from __future__ import annotations

import errno
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

REPO = Path(__file__).resolve().parents[2]
SAMPLES = REPO / "sample_logs"
LOG = SAMPLES / "puma_ref.csv"
GEOMETRY = SAMPLES / "puma_true.yaml"
TRUTH = SAMPLES / "puma_truth.yaml"
OLD_CONTENT = b"an existing output that must survive\n"


def _simulate(out: Path) -> list[Any]:
    return ["simulate", "--geometry", GEOMETRY, "--truth", TRUTH, "--session", "ref",
            "--samples", "60", "--seed", "3", "-o", out]


#: name -> (output file name, argv builder).  Inputs live in sample_logs/ (copied where the test
#: needs to own them).
COMMANDS: dict[str, tuple[str, Callable[[Path], list[Any]]]] = {
    "convert": ("out.csv", lambda out: ["convert", LOG, "-o", out]),
    "estimate": ("report.json", lambda out: ["estimate", LOG, "--geometry", GEOMETRY, "-o", out]),
    "simulate-csv": ("sim.csv", _simulate),
    "simulate-bag": ("sim.bag", _simulate),
    "simulate-mcap": ("sim.mcap", _simulate),
    "simulate-ros2": ("sim_ros2", _simulate),
    "plot-png": ("fig.png", lambda out: ["plot", LOG, "--geometry", GEOMETRY, "--kind", "sensing",
                                         "-o", out]),
    "plot-svg": ("fig.svg", lambda out: ["plot", LOG, "--geometry", GEOMETRY, "--kind",
                                         "residuals", "-o", out]),
    "plot-pdf": ("fig.pdf", lambda out: ["plot", LOG, "--geometry", GEOMETRY, "--kind",
                                         "observability", "-o", out]),
    "calibrate": ("calibrated.yaml", lambda out: [
        "calibrate", SAMPLES / "puma_ref.csv", SAMPLES / "puma_b.bag",
        "--geometry", SAMPLES / "puma_ruler.yaml", "--reference", SAMPLES / "puma_reference.yaml",
        "-o", out]),
}
# A ROS 2 bag folder is never replaced (like `ros2 bag record`): an existing one is refused.
NEVER_REPLACED = {"simulate-ros2"}


def _command(name: str) -> tuple[str, Callable[[Path], list[Any]]]:
    return COMMANDS[name]


def _folder_listing(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def _assert_one_error_line(result: Any, fragment: str = "") -> str:
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result
    assert lines[0].startswith("lcest: error:"), result
    assert "Traceback" not in result.stderr and "internal error" not in lines[0], result
    assert fragment in lines[0], result
    return lines[0]


def _existing(path: Path) -> None:
    if path.suffix:
        path.write_bytes(OLD_CONTENT)
    else:
        path.mkdir()
        (path / "metadata.yaml").write_bytes(OLD_CONTENT)


def _unchanged(path: Path) -> bool:
    target = path if path.suffix else path / "metadata.yaml"
    return target.read_bytes() == OLD_CONTENT and (
        bool(path.suffix) or _folder_listing(path) == ["metadata.yaml"])


@pytest.mark.parametrize("name", list(COMMANDS))
def test_success_leaves_only_the_output(run_cli: Any, tmp_path: Path, name: str) -> None:
    file_name, argv = _command(name)
    out = tmp_path / file_name
    result = run_cli(*argv(out))
    assert result.exit_code == 0, result
    assert _folder_listing(tmp_path) == [file_name]  # no .tmp or temp folder beside it
    assert out.exists()
    if out.is_file():
        assert out.stat().st_size > 0


@pytest.mark.parametrize("name", [n for n in COMMANDS if n not in NEVER_REPLACED])
def test_existing_output_is_replaced_whole(run_cli: Any, tmp_path: Path, name: str) -> None:
    file_name, argv = _command(name)
    out = tmp_path / file_name
    _existing(out)
    result = run_cli(*argv(out))
    assert result.exit_code == 0, result
    assert out.read_bytes() != OLD_CONTENT
    assert _folder_listing(tmp_path) == [file_name]


def test_existing_ros2_bag_folder_is_refused(run_cli: Any, tmp_path: Path) -> None:
    file_name, argv = _command("simulate-ros2")
    out = tmp_path / file_name
    _existing(out)
    result = run_cli(*argv(out))
    assert result.exit_code == 1
    _assert_one_error_line(result, str(out))
    assert _unchanged(out)
    assert _folder_listing(tmp_path) == [file_name]


@pytest.mark.parametrize("name", list(COMMANDS))
def test_interrupt_at_the_rename_leaves_nothing_behind(run_cli: Any, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       name: str) -> None:
    """Ctrl-C arriving just before the temporary output is renamed into place: exit non-zero
    with one line, no temporary left, an existing output untouched."""
    file_name, argv = _command(name)
    out = tmp_path / file_name
    if name not in NEVER_REPLACED:
        _existing(out)
    renames: list[str] = []

    def interrupted(src: Any, dst: Any, **kwargs: Any) -> None:
        if Path(dst).parent == tmp_path:
            renames.append(str(dst))
            raise KeyboardInterrupt
        real_replace(src, dst, **kwargs)

    real_replace = os.replace
    monkeypatch.setattr(os, "replace", interrupted)
    monkeypatch.setattr(os, "rename", interrupted)
    result = run_cli(*argv(out))
    monkeypatch.undo()
    assert renames, f"{name}: the output was not renamed into place (not written atomically?)"
    assert result.exit_code != 0, result
    assert "Traceback" not in result.stderr
    assert [line for line in result.stderr.splitlines() if line.strip()] == [
        next(line for line in result.stderr.splitlines() if line.startswith("lcest: error:"))]
    if name in NEVER_REPLACED:
        assert _folder_listing(tmp_path) == []
    else:
        assert _unchanged(out)
        assert _folder_listing(tmp_path) == [file_name]


def test_interrupt_is_exit_130_with_exactly_one_line(run_cli: Any, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    def interrupted(src: Any, dst: Any, **kwargs: Any) -> None:
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", interrupted)
    result = run_cli("convert", LOG, "-o", tmp_path / "out.csv")
    monkeypatch.undo()
    assert result.exit_code == 130, result
    _assert_one_error_line(result, "interrupted")


@pytest.mark.parametrize("name", ["convert", "estimate"])
def test_disk_full_while_writing_is_one_line_naming_the_output(
        run_cli: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, name: str) -> None:
    """The disk fills up while the output is flushed (ENOSPC from fsync): one error line naming
    the output file, nothing partial left, the existing output untouched."""
    file_name, argv = _command(name)
    out = tmp_path / file_name
    _existing(out)

    def full(fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    result = run_cli(*argv(out))
    monkeypatch.undo()
    assert result.exit_code == 1, result
    assert _unchanged(out)
    assert _folder_listing(tmp_path) == [file_name]
    assert "Traceback" not in result.stderr
    line = _assert_one_error_line(result, str(out))
    assert "space" in line.lower()


@pytest.mark.parametrize("name", ["convert", "estimate", "plot-png"])
def test_failing_input_leaves_the_existing_output_untouched(run_cli: Any, tmp_path: Path,
                                                            name: str) -> None:
    file_name, argv = _command(name)
    out = tmp_path / "out" / file_name
    out.parent.mkdir()
    _existing(out)
    broken = tmp_path / "broken.csv"
    broken.write_text("time,joint1\n0.0,0.1\n0.1\n")  # short row
    args = [broken if a == LOG else a for a in argv(out)]
    result = run_cli(*args)
    assert result.exit_code == 1, result
    _assert_one_error_line(result, str(broken))
    assert _unchanged(out)
    assert _folder_listing(out.parent) == [file_name]


# ------------------------------------------------------------------------------------------
# Refusals before any work


@pytest.mark.parametrize("spelling", ["same", "dot", "symlink"])
@pytest.mark.parametrize("verb", ["convert", "estimate"])
def test_output_onto_the_input_log_is_refused(run_cli: Any, tmp_path: Path, verb: str,
                                              spelling: str) -> None:
    log = tmp_path / "session.csv"
    shutil.copyfile(LOG, log)
    before = log.read_bytes()
    if spelling == "same":
        out: Path | str = log
    elif spelling == "dot":
        out = f"{tmp_path}/./session.csv"
    else:
        out = tmp_path / "link.csv"
        out.symlink_to(log)
    argv = ["convert", log, "-o", out] if verb == "convert" else [
        "estimate", log, "--geometry", GEOMETRY, "-o", out]
    result = run_cli(*argv)
    assert result.exit_code == 1, result
    _assert_one_error_line(result, "input")
    assert log.read_bytes() == before


@pytest.mark.parametrize("name", list(COMMANDS))
def test_missing_output_folder_is_one_line(run_cli: Any, tmp_path: Path, name: str) -> None:
    file_name, argv = _command(name)
    out = tmp_path / "no_such_folder" / file_name
    result = run_cli(*argv(out))
    assert result.exit_code == 1, result
    _assert_one_error_line(result, "does not exist")
    assert _folder_listing(tmp_path) == []


@pytest.mark.parametrize("name", list(COMMANDS))
def test_output_under_a_regular_file_is_one_line(run_cli: Any, tmp_path: Path,
                                                 name: str) -> None:
    """``somefile/out.csv``: the folder is a file (cannot be written, even by root)."""
    file_name, argv = _command(name)
    blocker = tmp_path / "somefile"
    blocker.write_bytes(b"x")
    result = run_cli(*argv(blocker / file_name))
    assert result.exit_code == 1, result
    _assert_one_error_line(result, str(blocker))
    assert blocker.read_bytes() == b"x"
    assert _folder_listing(tmp_path) == ["somefile"]


@pytest.mark.skipif(hasattr(os, "geteuid") and os.geteuid() == 0,
                    reason="root writes into read-only folders; covered by somefile/out.csv")
@pytest.mark.parametrize("name", ["convert", "estimate", "simulate-bag", "plot-png"])
def test_read_only_output_folder_is_one_line(run_cli: Any, tmp_path: Path, name: str) -> None:
    file_name, argv = _command(name)
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o555)
    try:
        result = run_cli(*argv(folder / file_name))
    finally:
        folder.chmod(0o755)
    assert result.exit_code == 1, result
    _assert_one_error_line(result, "not writable")
    assert _folder_listing(folder) == []


@pytest.mark.parametrize("name", ["convert", "estimate", "plot-png"])
def test_output_that_is_a_folder_is_refused(run_cli: Any, tmp_path: Path, name: str) -> None:
    file_name, argv = _command(name)
    out = tmp_path / file_name
    out.mkdir()
    (out / "keep").write_bytes(b"k")
    result = run_cli(*argv(out))
    assert result.exit_code == 1, result
    _assert_one_error_line(result, "directory")
    assert (out / "keep").read_bytes() == b"k"


# ------------------------------------------------------------------------------------------
# Report folders (estimate --report DIR, calibrate --report DIR): built aside, swapped in whole

REPORT_COMMANDS: dict[str, Callable[[Path], list[Any]]] = {
    "estimate": lambda out: ["estimate", LOG, "--geometry", GEOMETRY, "--report", out],
    "calibrate": lambda out: [
        "calibrate", SAMPLES / "puma_ref.csv", SAMPLES / "puma_b.bag",
        "--geometry", SAMPLES / "puma_ruler.yaml", "--reference", SAMPLES / "puma_reference.yaml",
        "-o", out.parent / "calibrated.yaml", "--report", out],
}


def _report_command(name: str) -> Callable[[Path], list[Any]]:
    return REPORT_COMMANDS[name]


def _old_report(folder: Path) -> None:
    folder.mkdir()
    (folder / "old_report.json").write_bytes(OLD_CONTENT)


@pytest.mark.parametrize("name", list(REPORT_COMMANDS))
def test_report_folder_replaces_an_old_one_whole(run_cli: Any, tmp_path: Path,
                                                 name: str) -> None:
    argv = _report_command(name)
    report = tmp_path / "report"
    _old_report(report)
    result = run_cli(*argv(report))
    assert result.exit_code == 0, result
    assert (report / "report.json").is_file()
    assert not (report / "old_report.json").exists()
    assert [p for p in _folder_listing(tmp_path) if p.startswith(".")] == []


def test_interrupt_while_swapping_report_folders_keeps_the_old_one(
        run_cli: Any, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    argv = _report_command("estimate")
    report = tmp_path / "report"
    _old_report(report)
    real_replace = os.replace
    pressed: list[bool] = []

    def interrupted(src: Any, dst: Any, **kwargs: Any) -> None:
        # Ctrl-C arrives once, during the rename of the new folder onto the old one's place.
        if Path(dst) == report and not pressed:
            pressed.append(True)
            raise KeyboardInterrupt
        real_replace(src, dst, **kwargs)

    monkeypatch.setattr(os, "replace", interrupted)
    result = run_cli(*argv(report))
    monkeypatch.undo()
    assert result.exit_code != 0
    assert (report / "old_report.json").read_bytes() == OLD_CONTENT
    assert _folder_listing(tmp_path) == ["report"]


@pytest.mark.parametrize("name", list(REPORT_COMMANDS))
def test_report_folder_with_missing_parent_is_one_line(run_cli: Any, tmp_path: Path,
                                                       name: str) -> None:
    argv = _report_command(name)
    result = run_cli(*argv(tmp_path / "no_such_folder" / "report"))
    assert result.exit_code == 1, result
    _assert_one_error_line(result, "does not exist")


def test_report_folder_is_checked_before_any_work(run_cli: Any, tmp_path: Path) -> None:
    argv = _report_command("estimate")
    result = run_cli(*argv(tmp_path / "no_such_folder" / "report"))
    assert result.exit_code == 1
    assert result.stdout == ""
