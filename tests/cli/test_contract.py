"""Small points of the CLI contract: windows, Ctrl-C in --follow, simulate's format, options a
plot kind ignores, short failure lines, results on stdout and the rest on stderr."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.conftest import MAX_MESSAGE, check_short_messages

SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"
LOG = str(SAMPLES / "puma_ref.csv")
TRUE = str(SAMPLES / "puma_true.yaml")


@pytest.mark.parametrize("command", [
    ["estimate", LOG, "-g", TRUE],
    ["calibrate", LOG, "-g", str(SAMPLES / "puma_ruler.yaml"), "-o", "never.yaml"],
    ["plot", LOG, "-g", TRUE, "-o", "never.png"],
])
def test_start_after_end_is_a_usage_error(run_cli, tmp_path, monkeypatch, command) -> None:
    monkeypatch.chdir(tmp_path)
    result = run_cli(*command, "--start", "5", "--end", "2")
    assert result.exit_code == 2, result
    assert "--start 5 s is not before --end 2 s" in result.stderr
    assert list(tmp_path.iterdir()) == []
    assert run_cli(*command, "--start", "2", "--end", "2").exit_code == 2


def test_simulate_refuses_a_suffix_its_format_contradicts(run_cli, tmp_path) -> None:
    out = tmp_path / "x.csv"
    result = run_cli("simulate", "-g", TRUE, "--truth", SAMPLES / "puma_truth.yaml", "-o", out,
                     "--format", "mcap", "--samples", "20")
    assert result.exit_code == 2, result
    assert "says csv but --format says mcap" in result.stderr
    assert not out.exists()
    # agreeing (or a folder name for a ROS 2 bag) is fine
    agreed = run_cli("simulate", "-g", TRUE, "--truth", SAMPLES / "puma_truth.yaml", "-o", out,
                     "--format", "csv", "--samples", "20", "--session", "ref")
    assert agreed.exit_code == 0, agreed
    assert out.is_file()


def test_plot_warns_about_options_its_kind_ignores(run_cli, tmp_path) -> None:
    out = tmp_path / "r.png"
    result = run_cli("plot", LOG, "-g", TRUE, "--kind", "residuals", "-o", out, "--end", "2",
                     "--truth", SAMPLES / "puma_truth.yaml", "--reference",
                     SAMPLES / "puma_reference.yaml", "--dpi", "30")
    assert result.exit_code == 0, result
    assert "--reference ignored: only --kind calibration reads it" in result.stderr
    assert "--truth ignored: --kind residuals draws no true points" in result.stderr
    assert out.is_file()
    sensing = run_cli("plot", LOG, "-g", TRUE, "--kind", "sensing", "-o", tmp_path / "s.png",
                      "--end", "2", "--truth", SAMPLES / "puma_truth.yaml", "--dpi", "30")
    assert sensing.exit_code == 0 and "ignored" not in sensing.stderr, sensing


def test_ctrl_c_during_follow_exits_130_after_the_final_line(tmp_path) -> None:
    growing = tmp_path / "growing.csv"
    rows = (SAMPLES / "puma_ref.csv").read_text().splitlines()
    growing.write_text("\n".join(rows[:400]) + "\n")  # a recording still running: no EOF
    process = subprocess.Popen(
        [sys.executable, "-m", "lcest.cli.main", "estimate", "--follow", str(growing), "-g",
         TRUE, "--every", "100"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    try:
        assert process.stdout is not None
        first = process.stdout.readline()  # the follow is running and waiting for more data
        assert json.loads(first)["samples"] == 100
        time.sleep(0.5)
        process.send_signal(signal.SIGINT)
        stdout, stderr = process.communicate(timeout=60)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 130, stderr
    last = json.loads(stdout.splitlines()[-1])
    assert last["final"] is True and last["stopped"] == "interrupted"
    assert "interrupted" in stderr and "Traceback" not in stderr


def test_estimate_results_on_stdout_warnings_on_stderr(run_cli, tmp_path) -> None:
    # two contacts, one of them not identifiable: the table on stdout, warnings on stderr
    geometry = tmp_path / "g.yaml"
    geometry.write_text(Path(TRUE).read_text() + """\
  - name: capsule
    link: link3
    shape: {type: capsule, point: [0, 0, 0], direction: [0, 0, 1], length: 0.43, radius: 0.05}
    environment: point
""")
    result = run_cli("estimate", LOG, "-g", geometry)
    assert result.exit_code == 3
    assert "warning" not in result.stdout
    assert "lcest: warning: " in result.stderr and "capsule" in result.stderr
    assert "forearm_edge:" in result.stdout and "verdict" in result.stdout


def test_calibrate_confirms_on_stderr_not_stdout(run_cli, tmp_path) -> None:
    out = tmp_path / "cal.yaml"
    result = run_cli("-v", "calibrate", LOG, str(SAMPLES / "puma_b.bag"), "-g",
                     SAMPLES / "puma_ruler.yaml", "-o", out, "--no-leave-one-out")
    assert result.exit_code == 0, result
    assert "wrote" not in result.stdout
    assert f"wrote {out}" in result.stderr
    assert "refined" in result.stdout or "held at prior" in result.stdout


def test_the_message_check_catches_long_lines_and_repeated_paths(tmp_path) -> None:
    path = tmp_path / "log.csv"
    path.write_text("x")
    check_short_messages(f"lcest: error: {path}: empty file; record it again\n")
    with pytest.raises(AssertionError, match="more than once"):
        check_short_messages(f"lcest: error: {path}: cannot open {path}\n")
    with pytest.raises(AssertionError, match="character message"):
        check_short_messages("lcest: error: " + "word " * 80 + "\n")
    # topic names look like paths but are not files: repeating them is fine
    check_short_messages("lcest: error: x: no topic /a; topics: /a (skipped: /a)\n")


def test_long_failures_are_cut_to_one_line_and_name_the_file_once(run_cli, tmp_path) -> None:
    from lcest.cli.main import QualityGateFailed, short_message

    from lcest.errors import LogReadError

    error = LogReadError(tmp_path / "a.db3", f"cannot open {tmp_path / 'a.db3'}: not a database")
    assert str(error).count(str(tmp_path)) == 1 and str(error).endswith("a.db3: not a database")
    long = short_message("lcest: error: f.csv: " + "x" * 1000 + " end; do this")
    assert len(long) <= MAX_MESSAGE and " ... " in long
    assert long.startswith("lcest: error: f.csv: x") and long.endswith("x end; do this")
    gate = QualityGateFailed(["first reason", "second", "third"], where="the report")
    assert gate.reason == "first reason (and 2 more: see the report)"
