"""``lcest estimate`` on the bundled sample logs: table, JSON schema, JSON lines, report file,
quality gate (exit 3), failing logs among good ones, parallel jobs, one-line errors.

The sample logs are the simulated PUMA 560 forearm-edge sessions of ``sample_logs/`` (0.02 deg
joint noise); their true contact points are in ``sample_logs/puma_truth.yaml``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
SAMPLES = REPO / "sample_logs"
TRUE_GEOMETRY = SAMPLES / "puma_true.yaml"
# Every sample log with its session in puma_truth.yaml, one of each format.
LOG_SESSIONS = {"puma_ref.csv": "ref", "puma_b.bag": "b", "puma_c_ros2": "c", "puma_d.csv": "d",
                "puma_e.mcap": "e"}
CONTACT_KEYS = {"name", "link", "environment", "position", "covariance", "std", "rms_residual",
                "sigma", "identifiable", "weak_direction", "condition", "link_point"}
RESULT_KEYS = {"log", "topic", "samples_used", "contacts", "warnings"}
TRUE_EDGE_POINT = np.array([0.06, -0.045, 0.0])  # puma_true.yaml, link3 frame, metres
TRUE_EDGE_DIRECTION = np.array([0.0, 0.0, 1.0])


def strict_json(text: str) -> Any:
    """Parse JSON refusing NaN and +-Infinity (which Python's json would accept)."""
    def refuse(token: str) -> Any:
        raise AssertionError(f"non-finite number {token} in JSON output")

    return json.loads(text, parse_constant=refuse)


def truth_points() -> dict[str, np.ndarray]:
    document = yaml.safe_load((SAMPLES / "puma_truth.yaml").read_text())
    return {s["name"]: np.array(s["environment"]["point"]) for s in document["sessions"]}


def sample(name: str) -> str:
    return str(SAMPLES / name)


@pytest.fixture(scope="module")
def all_logs_json(tmp_path_factory: pytest.TempPathFactory) -> tuple[str, str]:
    """``--json`` over every sample log, and the ``-o`` report of the same run."""
    import io
    import sys

    from lcest.cli.main import main

    report = tmp_path_factory.mktemp("estimate") / "report.json"
    out = io.StringIO()
    saved = sys.stdout
    sys.stdout = out
    try:
        with pytest.raises(SystemExit) as exit_info:
            main(["estimate", *map(sample, LOG_SESSIONS), "--geometry", str(TRUE_GEOMETRY),
                  "--json", "-o", str(report)])
    finally:
        sys.stdout = saved
    assert exit_info.value.code in (0, None)
    return out.getvalue(), report.read_text()


def test_json_follows_the_contract_and_finds_the_true_points(all_logs_json: tuple[str, str]
                                                             ) -> None:
    document = strict_json(all_logs_json[0])
    assert document["lcest"] == 1
    results = document["results"]
    assert [Path(r["log"]).name for r in results] == list(LOG_SESSIONS)  # input order
    truths = truth_points()
    for result in results:
        assert set(result) >= RESULT_KEYS, result.keys()
        assert result["samples_used"] == 1200
        assert "error" not in result or result["error"] is None
        (contact,) = result["contacts"]
        assert set(contact) >= CONTACT_KEYS, set(contact) ^ CONTACT_KEYS
        assert (contact["name"], contact["link"], contact["environment"]) == (
            "forearm_edge", "link3", "point")
        position = np.array(contact["position"])
        covariance = np.array(contact["covariance"])
        std = np.array(contact["std"])
        assert covariance.shape == (3, 3)
        np.testing.assert_allclose(covariance, covariance.T, rtol=0, atol=1e-18)
        assert np.all(np.linalg.eigvalsh(covariance) > 0)
        np.testing.assert_allclose(std, np.sqrt(np.diag(covariance)), rtol=1e-9)
        # Truth within 4 reported standard deviations per axis (0.02 deg joint noise gives
        # std of some hundredths of a millimetre).
        truth = truths[LOG_SESSIONS[Path(result["log"]).name]]
        error = np.abs(position - truth)
        assert np.all(error <= 4 * std), (result["log"], error, std)
        assert np.all(std < 2e-4)
        weak = np.array(contact["weak_direction"])
        assert abs(np.linalg.norm(weak) - 1) < 1e-9
        assert contact["identifiable"] is True
        assert contact["condition"] >= 1
        assert 0 < contact["rms_residual"] < 1e-3 and 0 < contact["sigma"] < 1e-3
        # The link point lies on the true edge (x, y of the edge, anywhere along z).
        link_point = np.array(contact["link_point"])
        offset = link_point - TRUE_EDGE_POINT
        off_edge = offset - offset.dot(TRUE_EDGE_DIRECTION) * TRUE_EDGE_DIRECTION
        assert np.linalg.norm(off_edge) < 1e-3, link_point


def test_report_file_holds_the_json_document(all_logs_json: tuple[str, str]) -> None:
    stdout, report = all_logs_json
    assert strict_json(report) == strict_json(stdout)


def test_table_output(run_cli: Any) -> None:
    result = run_cli("estimate", sample("puma_ref.csv"), sample("puma_e.mcap"),
                     "--geometry", TRUE_GEOMETRY)
    assert result.exit_code == 0, result
    assert result.stderr == ""
    text = result.stdout
    assert text.index("puma_ref.csv") < text.index("puma_e.mcap")  # input order
    assert text.count("forearm_edge: edge on link3 against an environment point") == 2
    truth = truth_points()["ref"]
    block = text[text.index("puma_ref.csv"):text.index("puma_e.mcap")]
    position_line = next(line for line in block.splitlines() if "position" in line)
    numbers = [float(v) for v in position_line.split("(")[1].split(")")[0].split(",")]
    std_line = next(line for line in block.splitlines() if line.strip().startswith("std"))
    stds = np.array([float(part.split()[1]) for part in std_line.split("std", 1)[1].split(",")])
    # within 4 std of the truth, plus the rounding of the printed 0.01 mm
    assert np.all(np.abs(np.array(numbers) - truth) <= 4 * stds * 1e-3 + 5e-6), (numbers, stds)
    assert "verdict       identifiable" in block
    assert "nan" not in text.lower()
    assert not text.lstrip().startswith("{")


def test_jsonl_one_object_per_log_in_input_order(run_cli: Any,
                                                 all_logs_json: tuple[str, str]) -> None:
    logs = ["puma_e.mcap", "puma_ref.csv", "puma_b.bag"]
    result = run_cli("estimate", *map(sample, logs), "--geometry", TRUE_GEOMETRY, "--jsonl")
    assert result.exit_code == 0, result
    lines = result.stdout.splitlines()
    assert len(lines) == 3
    objects = [strict_json(line) for line in lines]
    assert [Path(o["log"]).name for o in objects] == logs
    by_name = {Path(r["log"]).name: r for r in strict_json(all_logs_json[0])["results"]}
    for obj in objects:
        expected = by_name[Path(obj["log"]).name]
        np.testing.assert_allclose(obj["contacts"][0]["position"],
                                   expected["contacts"][0]["position"], rtol=0, atol=1e-12)


def test_json_and_jsonl_are_exclusive(run_cli: Any) -> None:
    result = run_cli("estimate", sample("puma_ref.csv"), "--geometry", TRUE_GEOMETRY, "--json",
                     "--jsonl")
    assert result.exit_code == 2
    assert "exclusive" in result.stderr


def test_unknown_contact_lists_the_contacts(run_cli: Any) -> None:
    result = run_cli("estimate", sample("puma_ref.csv"), "--geometry", TRUE_GEOMETRY,
                     "--contact", "elbow_tip")
    assert result.exit_code == 1
    (line,) = result.stderr.splitlines()
    assert line.startswith(f"lcest: error: {TRUE_GEOMETRY}:")
    assert "elbow_tip" in line and "forearm_edge" in line
    assert result.stdout == ""


def test_known_contact_is_selected(run_cli: Any) -> None:
    result = run_cli("estimate", sample("puma_ref.csv"), "--geometry", TRUE_GEOMETRY,
                     "--contact", "forearm_edge", "--json")
    assert result.exit_code == 0, result
    (contact,) = strict_json(result.stdout)["results"][0]["contacts"]
    assert contact["name"] == "forearm_edge"


def test_require_std_gate_exits_3_with_the_report_written(run_cli: Any, tmp_path: Path) -> None:
    report = tmp_path / "report.json"
    result = run_cli("estimate", sample("puma_ref.csv"), "--geometry", TRUE_GEOMETRY,
                     "--require-std", "1e-9", "-o", report, "--json")
    assert result.exit_code == 3, result
    assert "require-std" in result.stderr and "Traceback" not in result.stderr
    assert strict_json(report.read_text()) == strict_json(result.stdout)
    (contact,) = strict_json(report.read_text())["results"][0]["contacts"]
    assert max(contact["std"]) > 1e-9  # the report says why the gate failed
    relaxed = run_cli("estimate", sample("puma_ref.csv"), "--geometry", TRUE_GEOMETRY,
                      "--require-std", "0.001")
    assert relaxed.exit_code == 0, relaxed


def write_at_rest_log(path: Path, samples: int = 400, noise_deg: float = 0.02) -> Path:
    """The first pose of session ``ref`` held still, with seeded joint noise only."""
    from lcest.formats import read_log
    from lcest.formats.writers import write_log

    source = read_log(SAMPLES / "puma_ref.csv")
    rng = np.random.default_rng(11)
    position = source.position[:1] + np.deg2rad(noise_deg) * rng.standard_normal(
        (samples, source.position.shape[1]))
    stamps = source.stamps_ns[0] + np.arange(samples, dtype=np.int64) * 10_000_000
    return write_log(path, stamps, source.joint_names, position, format="csv")


def test_robot_at_rest_is_not_identifiable_exit_3(run_cli: Any, tmp_path: Path) -> None:
    log = write_at_rest_log(tmp_path / "at_rest.csv")
    report = tmp_path / "report.json"
    result = run_cli("estimate", log, "--geometry", TRUE_GEOMETRY, "--json", "-o", report)
    assert result.exit_code == 3, result
    assert "quality gate failed" in result.stderr and "Traceback" not in result.stderr
    (contact,) = strict_json(result.stdout)["results"][0]["contacts"]
    assert contact["identifiable"] is False
    assert strict_json(report.read_text()) == strict_json(result.stdout)


def test_one_bad_log_among_good_ones(run_cli: Any, tmp_path: Path) -> None:
    empty = tmp_path / "empty.bag"
    empty.write_bytes(b"")
    logs = [sample("puma_ref.csv"), str(empty), sample("puma_e.mcap")]
    result = run_cli("estimate", *logs, "--geometry", TRUE_GEOMETRY, "--json")
    assert result.exit_code == 1, result
    results = strict_json(result.stdout)["results"]
    assert [r["log"] for r in results] == logs
    assert results[1]["contacts"] == [] and str(empty) in results[1]["error"]
    for good in (results[0], results[2]):
        assert good.get("error") is None and len(good["contacts"]) == 1
    lines = result.stderr.splitlines()
    assert lines[0].startswith(f"lcest: error: {empty}:")
    assert lines[-1].startswith("lcest: error:") and "1 of 3" in lines[-1]
    assert "Traceback" not in result.stderr
    jsonl = run_cli("estimate", *logs, "--geometry", TRUE_GEOMETRY, "--jsonl")
    assert jsonl.exit_code == 1
    assert [strict_json(line)["log"] for line in jsonl.stdout.splitlines()] == logs


def test_single_bad_log_is_one_error_line(run_cli: Any, tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"\x89MCAP0\r\n" + b"\x01" * 40)
    result = run_cli("estimate", garbage, "--geometry", TRUE_GEOMETRY)
    assert result.exit_code == 1
    (line,) = result.stderr.splitlines()
    assert line.startswith(f"lcest: error: {garbage}:")


def test_jobs_2_is_identical_to_jobs_1(run_cli: Any, tmp_path: Path) -> None:
    logs = [sample(name) for name in ("puma_d.csv", "puma_b.bag", "puma_ref.csv")]
    empty = tmp_path / "empty.csv"
    empty.write_bytes(b"")
    logs.insert(1, str(empty))
    one = run_cli("estimate", *logs, "--geometry", TRUE_GEOMETRY, "--json", "--jobs", "1")
    two = run_cli("estimate", *logs, "--geometry", TRUE_GEOMETRY, "--json", "--jobs", "2")
    assert one.exit_code == two.exit_code == 1
    assert one.stdout == two.stdout
    assert [r["log"] for r in strict_json(two.stdout)["results"]] == logs


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("lcest: 1\nrobot: puma560\ncontacts: []\nextra_key: 1\n", "extra_key"),
        ("lcest: 1\nrobot: puma560\ncontacts:\n  - name: c\n    link: link99\n"
         "    shape: {type: point, point: [0, 0, 0]}\n    environment: plane\n", "link99"),
        ("lcest: 1\nrobot: puma560\ncontacts:\n  - name: c\n    link: link3\n"
         "    shape: {type: edge, point: [0, 0, 0], direction: [0, 0, 1]}\n"
         "    environment: point\n    sigma: -1\n", "sigma"),
        ("lcest: 1\nrobot: puma560\ncontacts: [\n", ""),
    ],
    ids=["unknown-key", "missing-link", "negative-sigma", "bad-yaml"],
)
def test_geometry_errors_are_one_line(run_cli: Any, tmp_path: Path, text: str,
                                      fragment: str) -> None:
    geometry = tmp_path / "geometry.yaml"
    geometry.write_text(text)
    report = tmp_path / "report.json"
    result = run_cli("estimate", sample("puma_ref.csv"), "--geometry", geometry, "-o", report)
    assert result.exit_code == 1, result
    (line,) = result.stderr.splitlines()
    assert line.startswith(f"lcest: error: {geometry}:"), line
    assert fragment in line
    assert "Traceback" not in result.stderr and "internal error" not in line
    assert not report.exists()


def test_missing_geometry_file(run_cli: Any, tmp_path: Path) -> None:
    result = run_cli("estimate", sample("puma_ref.csv"), "--geometry", tmp_path / "nope.yaml")
    assert result.exit_code == 1
    (line,) = result.stderr.splitlines()
    assert "nope.yaml" in line and line.startswith("lcest: error:")


def test_every_number_in_the_json_is_finite(all_logs_json: tuple[str, str]) -> None:
    def walk(value: Any) -> None:
        if isinstance(value, float):
            assert math.isfinite(value)
        elif isinstance(value, dict):
            for item in value.values():
                walk(item)
        elif isinstance(value, list):
            for item in value:
                walk(item)

    walk(strict_json(all_logs_json[0]))


def test_progress_bar_only_on_a_terminal(monkeypatch: Any) -> None:
    """Pipes and CI logs get no progress output; a terminal gets click's bar on stderr."""
    import io
    import sys

    from lcest.cli.options import progress

    monkeypatch.setattr(sys, "stderr", io.StringIO())
    with progress(iter([1, 2, 3]), 3, "estimating") as items:
        assert list(items) == [1, 2, 3]
    assert sys.stderr.getvalue() == ""

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    monkeypatch.setattr(sys, "stderr", Terminal())
    with progress(iter([1, 2, 3]), 3, "estimating") as items:
        assert list(items) == [1, 2, 3]
    assert "estimating" in sys.stderr.getvalue()
