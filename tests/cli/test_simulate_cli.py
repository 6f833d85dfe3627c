"""``lcest simulate`` through the real entry point: outputs, reproducibility, one-line errors."""

from __future__ import annotations

import re

import numpy as np
import pytest

TRUTH = """\
lcest: 1
rate_hz: 100
sessions:
  - name: armrest
    contact: forearm_edge
    environment: {touch: {along: 0.25}}
    motion:
      start: {joint1: 0.2, joint2: 0.3, joint3: -1.9}
      sweep: {joint2: [-0.15, 0.15]}
      solve: [joint3]
"""


@pytest.fixture
def files(tmp_path, forearm_edge_geometry):
    (tmp_path / "geometry.yaml").write_text(forearm_edge_geometry)
    (tmp_path / "truth.yaml").write_text(TRUTH)
    return tmp_path


def _args(files, output, *extra):
    return ("simulate", "--geometry", files / "geometry.yaml", "--truth", files / "truth.yaml",
            "-o", output, *extra)


def _one_error_line(result, *fragments):
    assert result.exit_code == 1, result
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("lcest: error: ")
    assert "Traceback" not in result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_writes_csv_and_reports_the_truth(run_cli, files):
    out = files / "session.csv"
    result = run_cli(*_args(files, out, "--samples", "300", "--seed", "2"))
    assert result.exit_code == 0, result
    assert re.search(r"session\.csv: 300 samples \(300 in contact, 0 outliers\) of session "
                     r"armrest; contact forearm_edge \(edge on link3\) against point \[", result.stdout)
    lines = out.read_text().splitlines()
    assert lines[0] == "time,joint1,joint2,joint3,joint4,joint5,joint6"
    assert len(lines) == 301


def test_seed_gives_identical_bytes(run_cli, files):
    outputs = []
    for name, seed in (("a.csv", "5"), ("b.csv", "5"), ("c.csv", "6")):
        result = run_cli(*_args(files, files / name, "--samples", "100", "--seed", seed,
                                "--outliers", "0.05", "--approach", "0.2"))
        assert result.exit_code == 0, result
        outputs.append((files / name).read_bytes())
    assert outputs[0] == outputs[1] != outputs[2]


@pytest.mark.parametrize(
    "name,extra",
    [("s.bag", ()), ("s.mcap", ()), ("s_bag", ()), ("s_db", ("--ros2-storage", "sqlite3")),
     ("s.log", ("--format", "csv"))],
)
def test_every_format_reads_back(run_cli, files, name, extra):
    out = files / name
    result = run_cli(*_args(files, out, "--samples", "120", "--noise-deg", "0", *extra))
    assert result.exit_code == 0, result
    assert out.exists()
    from lcest.formats import read_log

    joint_log = read_log(out)
    assert len(joint_log) == 120
    assert joint_log.joint_names[:3] == ("joint1", "joint2", "joint3")
    np.testing.assert_array_equal(np.diff(joint_log.stamps_ns), 10_000_000)
    assert np.ptp(joint_log.column("joint1")) == 0.0  # joint 1 held, noise off


def test_bad_truth_key_is_one_line(run_cli, files):
    (files / "truth.yaml").write_text(TRUTH.replace("sweep:", "swep:"))
    result = run_cli(*_args(files, files / "s.csv"))
    _one_error_line(result, "truth.yaml", "sessions[0].motion.swep: unknown key")
    assert not (files / "s.csv").exists()


def test_unknown_contact_is_one_line(run_cli, files):
    result = run_cli(*_args(files, files / "s.csv", "--contact", "forearm"))
    _one_error_line(result, "geometry.yaml", "no contact named 'forearm'", "forearm_edge")


def test_missing_output_folder_is_one_line(run_cli, files):
    for output in (files / "missing" / "s.csv", files / "missing" / "bag_folder"):
        result = run_cli(*_args(files, output))
        _one_error_line(result, str(output), "does not exist")


def test_existing_bag_folder_and_unknown_suffix(run_cli, files):
    (files / "bag").mkdir()
    _one_error_line(run_cli(*_args(files, files / "bag")), "already exists")
    _one_error_line(run_cli(*_args(files, files / "s.txt")), "cannot tell the log format")


def test_unreachable_motion_is_one_line(run_cli, files):
    (files / "truth.yaml").write_text(TRUTH.replace("solve: [joint3]", "solve: [joint5]"))
    _one_error_line(run_cli(*_args(files, files / "s.csv")), "truth.yaml", "solve: joint5")
    assert not (files / "s.csv").exists()


def test_help_has_an_example(run_cli):
    result = run_cli("simulate", "--help")
    assert result.exit_code == 0
    assert "  lcest simulate --geometry puma_true.yaml" in result.stdout


def test_csv_to_stdout(run_cli, files):
    result = run_cli(*_args(files, "-", "--samples", "50", "--noise-deg", "0"))
    assert result.exit_code == 0, result
    lines = result.stdout.splitlines()
    assert lines[0] == "time,joint1,joint2,joint3,joint4,joint5,joint6" and len(lines) == 51
    assert "stdout: 50 samples" in result.stderr
    _one_error_line(run_cli(*_args(files, "-", "--format", "bag")), "only CSV can be written")
