"""Ctrl-C (SIGINT) in the middle of a long run leaves no partial or temporary file behind.

A real ``lcest`` process (``python -m lcest.cli.main``) converts a 1M-row CSV, or simulates a
1M-sample bag; SIGINT is sent once its temporary output exists in the output folder (or, in one
case, while it is still reading).  It must exit non-zero with a single error line and no
traceback, leave no temporary file, and leave an existing output byte for byte as it was.
A command with several outputs (``-o`` and ``--report DIR``) interrupted between them leaves
none of them (they appear together or not at all, `lcest.atomic.atomic_outputs`).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
SAMPLES = REPO / "sample_logs"
OLD_CONTENT = b"time,joint1\n0.0,0.5\n"  # an earlier output the interrupted run must not touch
ROWS = 1_000_000
JOINTS = 6
START_TIMEOUT_S = 90  # generous: the machine is shared with other test runs

pytestmark = pytest.mark.slow


def write_big_csv(path: Path, rows: int = ROWS) -> None:
    """A wide CSV of ``rows`` samples at 1 kHz, written fast (text built with numpy, not with
    a per-row formatter): 1000 distinct rows of joint values repeated under increasing times."""
    rng = np.random.default_rng(42)
    block = rng.uniform(-2, 2, (1000, JOINTS))
    values = [",".join(f"{v:.9f}" for v in row) for row in block]
    start_ms = 1_700_000_000_000
    times = np.arange(rows, dtype=np.int64) + start_ms
    seconds, millis = np.divmod(times, 1000)
    stamps = np.char.add(np.char.add(seconds.astype(str), "."),
                         np.char.zfill(millis.astype(str), 3))
    header = "time," + ",".join(f"joint{i + 1}" for i in range(JOINTS))
    with path.open("w") as handle:
        handle.write(header + "\n")
        for begin in range(0, rows, 100_000):
            chunk = stamps[begin:begin + 100_000]
            handle.write("\n".join(f"{t},{values[(begin + i) % 1000]}"
                                   for i, t in enumerate(chunk.tolist())))
            handle.write("\n")


@pytest.fixture(scope="module")
def big_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("big") / "big.csv"
    write_big_csv(path)
    return path


def _start(args: list[str], cwd: Path) -> subprocess.Popen[bytes]:
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    env.pop("LCEST_DEBUG", None)
    return subprocess.Popen([sys.executable, "-m", "lcest.cli.main", *args], cwd=cwd,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)


def _temporaries(folder: Path, name: str) -> list[Path]:
    """What `lcest.atomic` creates beside ``name`` while writing it: ``.name.*`` files/folders."""
    return [p for p in folder.iterdir() if p.name.startswith(f".{name}.")]


def _wait_for_temporary(process: subprocess.Popen[bytes], folder: Path, name: str) -> None:
    deadline = time.monotonic() + START_TIMEOUT_S
    while not _temporaries(folder, name):
        if process.poll() is not None:
            _, err = process.communicate()
            pytest.fail(f"lcest finished (exit {process.returncode}) before its temporary output "
                        f"appeared: {err.decode()[-500:]}")
        if time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"no temporary output within {START_TIMEOUT_S} s")
        time.sleep(0.005)


def _interrupt(process: subprocess.Popen[bytes]) -> tuple[int, str]:
    process.send_signal(signal.SIGINT)
    try:
        _, err = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        process.kill()
        pytest.fail("lcest did not stop within 60 s of SIGINT")
    return process.returncode, err.decode()


def _assert_one_error_line(stderr: str) -> None:
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("lcest: error:"), stderr


def test_sigint_while_writing_csv_leaves_existing_output_untouched(big_csv: Path,
                                                                   tmp_path: Path) -> None:
    out = tmp_path / "out.csv"
    out.write_bytes(OLD_CONTENT)
    process = _start(["convert", str(big_csv), "-o", str(out)], tmp_path)
    _wait_for_temporary(process, tmp_path, out.name)
    code, stderr = _interrupt(process)
    assert code != 0
    _assert_one_error_line(stderr)
    assert out.read_bytes() == OLD_CONTENT
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.csv"]


def _wait_until_reading(process: subprocess.Popen[bytes], log: Path) -> None:
    """Until the process holds ``log`` open (seen in /proc/PID/fd): it is reading it."""
    fd_dir = Path(f"/proc/{process.pid}/fd")
    deadline = time.monotonic() + START_TIMEOUT_S
    while time.monotonic() < deadline and process.poll() is None:
        try:
            if any(os.readlink(fd) == str(log) for fd in fd_dir.iterdir()):
                return
        except OSError:  # an fd closed while we looked
            pass
        time.sleep(0.005)
    process.kill()
    pytest.fail(f"lcest never opened {log}")


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="needs /proc to see open files")
def test_sigint_while_reading_creates_no_output(big_csv: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.csv"
    process = _start(["convert", str(big_csv), "-o", str(out)], tmp_path)
    _wait_until_reading(process, big_csv)
    code, stderr = _interrupt(process)
    assert code != 0
    _assert_one_error_line(stderr)
    assert list(tmp_path.iterdir()) == []


def test_sigint_while_simulating_a_bag(tmp_path: Path) -> None:
    out = tmp_path / "sim.bag"
    samples = ROWS
    for _attempt in range(3):
        out.write_bytes(OLD_CONTENT)
        process = _start(["simulate", "--geometry", str(SAMPLES / "puma_true.yaml"), "--truth",
                          str(SAMPLES / "puma_truth.yaml"), "--session", "ref", "--samples",
                          str(samples), "-o", str(out)], tmp_path)
        _wait_for_temporary(process, tmp_path, out.name)
        code, stderr = _interrupt(process)
        if code != 0 or out.read_bytes() == OLD_CONTENT:
            break
        # The bag was finished before the signal landed (seen once in CI): the race was lost,
        # not the property; try again with a longer write.  A run that ignored SIGINT would
        # finish every time and fail below.
        samples *= 2
    assert code != 0
    _assert_one_error_line(stderr)
    assert out.read_bytes() == OLD_CONTENT
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim.bag"]


#: Commands with an ``-o`` file and a ``--report DIR`` (written in that order).
REPORTING = {
    "estimate": lambda out, report: [
        "estimate", str(SAMPLES / "puma_ref.csv"), "--geometry", str(SAMPLES / "puma_true.yaml"),
        "-o", str(out), "--report", str(report)],
    "calibrate": lambda out, report: [
        "calibrate", str(SAMPLES / "puma_ref.csv"), str(SAMPLES / "puma_b.bag"),
        str(SAMPLES / "puma_d.csv"), "--geometry", str(SAMPLES / "puma_ruler.yaml"),
        "--reference", str(SAMPLES / "puma_reference.yaml"), "--no-leave-one-out",
        "-o", str(out), "--report", str(report)],
}


@pytest.mark.parametrize("command", list(REPORTING))
def test_sigint_after_the_output_file_before_the_report_leaves_neither(tmp_path: Path,
                                                                       command: str) -> None:
    # the outputs of one run appear together or not at all: Ctrl-C while the report folder is
    # being written (-o is complete by then) must not leave the new -o file behind
    out = tmp_path / ("estimate.json" if command == "estimate" else "calibrated.yaml")
    report = tmp_path / "report"
    for _attempt in range(3):
        out.write_bytes(OLD_CONTENT)
        shutil.rmtree(report, ignore_errors=True)
        report.mkdir()
        (report / "old.txt").write_bytes(OLD_CONTENT)
        process = _start(REPORTING[command](out, report), tmp_path)
        _wait_for_temporary(process, tmp_path, report.name)
        # in the window: -o is written (staged beside it, or already replaced)
        assert _temporaries(tmp_path, out.name) or out.read_bytes() != OLD_CONTENT
        code, stderr = _interrupt(process)
        if code != 0:
            break
        # the run finished before the signal landed (the race was lost, not the property)
        assert out.read_bytes() != OLD_CONTENT and (report / "report.json").is_file()
    assert code == 130, stderr
    _assert_one_error_line(stderr)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([out.name, report.name])
    if out.read_bytes() == OLD_CONTENT:  # the usual case: nothing of the run is left
        assert [p.name for p in report.iterdir()] == ["old.txt"]
    else:  # the signal came during the final renames: they finished first, all of them
        assert (report / "report.json").is_file(), "the run's -o file is left without its report"
        assert not (report / "old.txt").exists()
