"""Progress on stderr only on a terminal (a pseudo-terminal here), never in a pipe or with -q;
the library reports it through `lcest.progress` without printing."""

from __future__ import annotations

import os
import pty
import subprocess
import sys
from pathlib import Path

from lcest.progress import END, reporting

SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"


def _run(args: list[str], cwd: Path, *, tty: bool) -> tuple[int, str, str]:
    """Run lcest with stderr on a pseudo-terminal (``tty``) or a pipe: (exit, stdout, stderr)."""
    command = [sys.executable, "-m", "lcest.cli.main", *args]
    if not tty:
        done = subprocess.run(command, check=False, cwd=cwd, capture_output=True, text=True,
                              timeout=300)
        return done.returncode, done.stdout, done.stderr
    master, slave = pty.openpty()
    process = subprocess.Popen(command, cwd=cwd, stdout=subprocess.PIPE, stderr=slave,
                               env={**os.environ, "COLUMNS": "100"})
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    stdout = process.communicate(timeout=300)[0].decode()
    os.close(master)
    return process.returncode, stdout, b"".join(chunks).decode(errors="replace")


def test_progress_and_the_written_line_only_on_a_terminal(tmp_path: Path) -> None:
    args = ["estimate", str(SAMPLES / "puma_ref.csv"), str(SAMPLES / "puma_d.csv"), "-g",
            str(SAMPLES / "puma_true.yaml"), "-o", "r.json"]
    code, stdout, stderr = _run(args, tmp_path, tty=True)
    assert code == 0, stderr
    assert "logs estimated" in stderr and "2/2" in stderr
    assert "lcest: wrote r.json" in stderr
    assert "logs estimated" not in stdout  # results stay clean
    code, piped_out, piped_err = _run(args, tmp_path, tty=False)
    assert code == 0 and piped_err == "", piped_err
    assert piped_out == stdout.replace("\r\n", "\n")
    code, _, quiet = _run(["-q", *args], tmp_path, tty=True)
    assert code == 0 and quiet.strip() == "", quiet


def test_calibrate_reports_logs_read_and_solver_evaluations() -> None:
    from lcest.calib.calibrate import CalibrationOptions
    from lcest.calib.run import calibrate_logs

    calls: list[tuple[str, int, int | None]] = []
    with reporting(lambda stage, done, total: calls.append((stage, done, total))):
        result = calibrate_logs([SAMPLES / "puma_ref.csv", SAMPLES / "puma_d.csv"],
                                SAMPLES / "puma_ruler.yaml")
    reads = [c for c in calls if c[0] == "reading logs"]
    assert [done for _, done, _ in reads] == [0, 1, 2] and reads[0][2] == 2
    evaluations = [done for stage, done, _ in calls if stage == "solver evaluations"]
    # the count restarts with each solve and is bounded by a solve's budget (the whitened
    # re-solve from the plain optimum takes about 25 evaluations, the final one 5)
    assert evaluations and max(evaluations) <= CalibrationOptions().max_nfev + 2
    assert max(evaluations) >= result.nfev
    assert all(done != END for _, done, _ in reads)
    # without a reporter nothing is recorded and nothing printed
    calls.clear()
    calibrate_logs([SAMPLES / "puma_ref.csv"], SAMPLES / "puma_ruler.yaml")
    assert calls == []
