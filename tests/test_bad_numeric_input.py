"""Numeric bad input: NaN/inf in logs and geometry, zero-length directions, duplicate stamps, logs
too short or too still to say anything.  Each ends in a clean result, a clear one-line error
(exit 1) or the quality gate (exit 3); never a NaN or infinity in the output.

Logs are written in ``tmp_path`` with `lcest.formats.writers.write_log` (every format) from the
bundled PUMA session ``sample_logs/puma_ref.csv`` or from seeded random joints.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from lcest.formats import read_log
from lcest.formats.writers import write_log

from lcest.errors import GeometryError, LcestError
from lcest.geometry import load_geometry

REPO = Path(__file__).resolve().parents[1]
SAMPLES = REPO / "sample_logs"
TRUE_GEOMETRY = SAMPLES / "puma_true.yaml"
T0_NS = 1_700_000_000_000_000_000
FORMATS = {"csv": "log.csv", "bag": "log.bag", "mcap": "log.mcap", "ros2": "log_ros2"}


def strict_json(text: str) -> Any:
    """Parse JSON, refusing NaN and +-Infinity (Python's json accepts them by default)."""
    def refuse(token: str) -> Any:
        raise AssertionError(f"non-finite number {token} in JSON output")

    return json.loads(text, parse_constant=refuse)


def assert_all_finite(value: Any) -> None:
    if isinstance(value, float):
        assert math.isfinite(value)
    elif isinstance(value, dict):
        for item in value.values():
            assert_all_finite(item)
    elif isinstance(value, list):
        for item in value:
            assert_all_finite(item)


def puma_session() -> Any:
    return read_log(SAMPLES / "puma_ref.csv")


def write(path: Path, stamps: np.ndarray, names: tuple[str, ...], position: np.ndarray,
          fmt: str) -> Path:
    return write_log(path, stamps.astype(np.int64), names, position, format=fmt,  # type: ignore[arg-type]
                     ros2_storage="sqlite3")


def assert_one_error_line(result: Any, path: Path | str) -> str:
    assert result.exit_code == 1, result
    lines = result.stderr.splitlines()
    assert len(lines) == 1, result
    assert lines[0].startswith(f"lcest: error: {path}"), lines[0]
    assert "Traceback" not in result.stderr and "internal error" not in lines[0]
    return lines[0]


# ------------------------------------------------------------------------------------------
# NaN / inf in logs: rows dropped and counted


@pytest.mark.parametrize("fmt", list(FORMATS))
def test_non_finite_rows_are_dropped_and_counted(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(3)
    n = 60
    stamps = T0_NS + np.arange(n, dtype=np.int64) * 10_000_000
    names = ("j1", "j2", "j3")
    position = rng.uniform(-1, 1, (n, 3))
    bad_rows = np.array([0, 7, 8, 31, 59])
    position[bad_rows, rng.integers(0, 3, bad_rows.size)] = [np.nan, np.inf, -np.inf, np.nan,
                                                             np.inf]
    path = write(tmp_path / FORMATS[fmt], stamps, names, position, fmt)
    joint_log = read_log(path)
    keep = np.setdiff1d(np.arange(n), bad_rows)
    assert joint_log.counts.non_finite == bad_rows.size
    assert any("NaN/inf" in w and str(bad_rows.size) in w for w in joint_log.warnings)
    np.testing.assert_array_equal(joint_log.stamps_ns, stamps[keep])
    np.testing.assert_array_equal(joint_log.position, position[keep])


@pytest.mark.parametrize("token", ["nan", "NaN", "inf", "-inf", "Infinity", "1e999"])
def test_csv_non_finite_tokens_drop_their_row(tmp_path: Path, token: str) -> None:
    path = tmp_path / "log.csv"
    path.write_text(f"time,a,b\n1.0,0.1,0.2\n2.0,{token},0.3\n3.0,0.3,0.4\n4.0,0.5,0.6\n")
    joint_log = read_log(path)
    assert joint_log.counts.non_finite == 1
    np.testing.assert_array_equal(joint_log.position, [[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])


@pytest.mark.parametrize("token", ["nan", "inf", "-inf", "1e999"])
def test_csv_non_finite_time_is_refused_or_dropped(tmp_path: Path, token: str) -> None:
    """A NaN or infinite time cannot be placed: the row is refused clearly (or dropped and
    counted), never turned into a garbage stamp."""
    path = tmp_path / "log.csv"
    path.write_text(f"time,a\n1.0,0.1\n{token},0.2\n3.0,0.3\n")
    try:
        joint_log = read_log(path)
    except LcestError as exc:
        assert str(path) in str(exc) and "time" in exc.message
        return
    np.testing.assert_array_equal(joint_log.stamps_ns, [1_000_000_000, 3_000_000_000])


def test_all_rows_non_finite_is_an_error(tmp_path: Path, run_cli: Any) -> None:
    path = tmp_path / "log.csv"
    path.write_text("time,a,b\n1.0,nan,0.2\n2.0,0.1,inf\n")
    line = assert_one_error_line(run_cli("convert", path, "-o", tmp_path / "out.csv"), path)
    assert "NaN/inf" in line
    assert not (tmp_path / "out.csv").exists()


def test_estimate_on_a_log_with_non_finite_rows(tmp_path: Path, run_cli: Any) -> None:
    """NaN rows in a PUMA session are dropped; the estimate of the remaining samples equals the
    estimate of the clean samples alone, and the report says what was dropped."""
    session = puma_session()
    position = session.position.copy()
    rng = np.random.default_rng(5)
    bad = rng.choice(position.shape[0], 25, replace=False)
    position[bad, rng.integers(0, position.shape[1], bad.size)] = np.nan
    dirty = write(tmp_path / "dirty.mcap", session.stamps_ns, session.joint_names, position,
                  "mcap")
    keep = np.setdiff1d(np.arange(position.shape[0]), bad)
    clean = write(tmp_path / "clean.mcap", session.stamps_ns[keep], session.joint_names,
                  position[keep], "mcap")
    result = run_cli("estimate", dirty, clean, "--geometry", TRUE_GEOMETRY, "--json")
    assert result.exit_code == 0, result
    dirty_result, clean_result = strict_json(result.stdout)["results"]
    assert dirty_result["samples_used"] == clean_result["samples_used"] == keep.size
    assert any("NaN/inf" in w for w in dirty_result["warnings"]), dirty_result["warnings"]
    np.testing.assert_allclose(dirty_result["contacts"][0]["position"],
                               clean_result["contacts"][0]["position"], rtol=0, atol=1e-12)


# ------------------------------------------------------------------------------------------
# Duplicate stamps


@pytest.mark.parametrize("fmt", ["csv", "bag", "mcap"])
def test_duplicate_stamps_are_dropped_and_counted(tmp_path: Path, fmt: str) -> None:
    rng = np.random.default_rng(8)
    n = 40
    stamps = T0_NS + np.arange(n, dtype=np.int64) * 10_000_000
    position = rng.uniform(-1, 1, (n, 2))
    # rows 10 and 20 repeated exactly; row 30's stamp repeated with other values
    stamps = np.insert(stamps, [11, 21, 31], stamps[[10, 20, 30]])
    position = np.insert(position, [11, 21, 31], np.vstack([position[10], position[20],
                                                            position[30] + 0.5]), axis=0)
    path = write(tmp_path / FORMATS[fmt], stamps, ("a", "b"), position, fmt)
    joint_log = read_log(path)
    assert joint_log.counts.duplicates == 2
    assert joint_log.counts.conflicting_duplicates == 1
    assert len(joint_log) == n
    assert np.all(np.diff(joint_log.stamps_ns) > 0)
    assert any("duplicate" in w for w in joint_log.warnings)
    assert any("repeat an earlier stamp" in w for w in joint_log.warnings)


def test_estimate_with_duplicated_samples_matches_the_clean_log(tmp_path: Path,
                                                                 run_cli: Any) -> None:
    session = puma_session()
    doubled = np.repeat(np.arange(len(session)), 2)  # every sample recorded twice
    path = write(tmp_path / "twice.csv", session.stamps_ns[doubled], session.joint_names,
                 session.position[doubled], "csv")
    result = run_cli("estimate", path, SAMPLES / "puma_ref.csv", "--geometry", TRUE_GEOMETRY,
                     "--json")
    assert result.exit_code == 0, result
    twice, original = strict_json(result.stdout)["results"]
    assert twice["samples_used"] == original["samples_used"] == len(session)
    np.testing.assert_allclose(twice["contacts"][0]["position"],
                               original["contacts"][0]["position"], rtol=0, atol=1e-9)


# ------------------------------------------------------------------------------------------
# Logs too short or too still


def _puma_log(tmp_path: Path, name: str, rows: np.ndarray, fmt: str = "csv") -> Path:
    session = puma_session()
    position = session.position[rows]
    stamps = session.stamps_ns[0] + np.arange(rows.size, dtype=np.int64) * 10_000_000
    return write(tmp_path / f"{name}.{'csv' if fmt == 'csv' else fmt}", stamps,
                 session.joint_names, position, fmt)


@pytest.mark.parametrize("samples", [1, 2, 3])
def test_too_few_samples_is_a_clear_error(tmp_path: Path, run_cli: Any, samples: int) -> None:
    path = _puma_log(tmp_path, f"n{samples}", np.arange(samples) * 300)
    report = tmp_path / "report.json"
    result = run_cli("estimate", path, "--geometry", TRUE_GEOMETRY, "--json", "-o", report)
    line = assert_one_error_line(result, path)
    assert f"{samples} samples" in line
    assert result.stdout == ""
    assert not report.exists()


def test_too_few_samples_among_good_logs_is_an_error_record(tmp_path: Path,
                                                            run_cli: Any) -> None:
    short = _puma_log(tmp_path, "n2", np.array([0, 600]))
    result = run_cli("estimate", SAMPLES / "puma_ref.csv", short, "--geometry", TRUE_GEOMETRY,
                     "--jsonl")
    assert result.exit_code == 1
    good, bad = (strict_json(line) for line in result.stdout.splitlines())
    assert good["contacts"] and not bad["contacts"]
    assert "2 samples" in bad["error"]


@pytest.mark.parametrize("samples", [4, 200])
def test_all_identical_samples_fail_the_quality_gate(tmp_path: Path, run_cli: Any,
                                                     samples: int) -> None:
    """The robot never moved: not identifiable (exit 3), the report written, and no NaN or
    infinity anywhere in it (undetermined numbers are null)."""
    path = _puma_log(tmp_path, "still", np.zeros(samples, dtype=np.intp))
    report = tmp_path / "report.json"
    result = run_cli("estimate", path, "--geometry", TRUE_GEOMETRY, "--json", "-o", report)
    assert result.exit_code == 3, result
    assert "not identifiable" in result.stderr and "Traceback" not in result.stderr
    document = strict_json(result.stdout)
    assert strict_json(report.read_text()) == document
    assert_all_finite(document)
    (contact,) = document["results"][0]["contacts"]
    assert contact["identifiable"] is False
    table = run_cli("estimate", path, "--geometry", TRUE_GEOMETRY)
    assert table.exit_code == 3
    assert "nan" not in table.stdout.lower() and "inf " not in table.stdout.lower()


def test_two_distinct_poses_repeated_fail_cleanly(tmp_path: Path, run_cli: Any) -> None:
    """Two poses visited back and forth (many samples, two distinct lines): exit 3 or a clear
    error, never NaN."""
    rows = np.tile([0, 1199], 100)
    path = _puma_log(tmp_path, "two_poses", rows)
    result = run_cli("estimate", path, "--geometry", TRUE_GEOMETRY, "--json")
    assert result.exit_code in (0, 1, 3), result
    assert "Traceback" not in result.stderr
    if result.exit_code == 1:
        assert_one_error_line(result, path)
    else:
        assert_all_finite(strict_json(result.stdout))


# ------------------------------------------------------------------------------------------
# NaN / inf and zero-length vectors in geometry: refused, key named

_GEOMETRY = """lcest: 1
robot: puma560
contacts:
  - name: c
    link: link3
    shape: {shape}
    environment: {environment}
{extra}"""

_BAD_GEOMETRY = [
    ("{type: edge, point: [.nan, 0, 0], direction: [0, 0, 1]}", "point", "", "shape.point"),
    ("{type: edge, point: [0, 0, 0], direction: [0, .inf, 1]}", "point", "", "shape.direction"),
    ("{type: edge, point: [0, 0, 0], direction: [0, 0, 0]}", "point", "", "shape.direction"),
    ("{type: edge, point: [0, 0, 0], direction: [1e-300, 0, 0]}", "point", "",
     "shape.direction"),
    ("{type: face, point: [0, 0, 0], normal: [0, 0, 0]}", "point", "", "shape.normal"),
    ("{type: face, point: [0, 0, 0], normal: [0, 0, -.inf]}", "point", "", "shape.normal"),
    ("{type: capsule, point: [0, 0, 0], direction: [0, 0, 1], length: .nan, radius: 0.01}",
     "point", "", "shape.length"),
    ("{type: capsule, point: [0, 0, 0], direction: [0, 0, 0], length: 0.1, radius: 0.01}",
     "point", "", "shape.direction"),
    ("{type: sphere, center: [0, 0, 0], radius: .inf}", "point", "", "shape.radius"),
    ("{type: box, size: [0.1, .nan, 0.1]}", "plane", "", "shape.size"),
    ("{type: point, point: [0, 0, .nan]}", "plane", "", "shape.point"),
    ("{type: edge, point: [1e400, 0, 0], direction: [0, 0, 1]}", "point", "", "shape.point"),
    ("{type: edge, point: [0, 0, 0], direction: [0, 0, 1]}", "point", "    sigma: .nan\n",
     "sigma"),
    ("{type: edge, point: [0, 0, 0], direction: [0, 0, 1]}", "point", "    sigma: -.inf\n",
     "sigma"),
    ("{type: edge, point: [0, 0, 0], direction: [0, 0, 1]}", "point",
     "    prior: {point: .nan, direction_deg: 5}\n", "prior.point"),
    ("{type: edge, point: [0, 0, 0], direction: [0, 0, 1]}", "point",
     "    prior: {point: 0.03, direction_deg: .inf}\n", "prior.direction_deg"),
]


@pytest.mark.parametrize(("shape", "environment", "extra", "key"), _BAD_GEOMETRY,
                         ids=[case[3] + f"-{i}" for i, case in enumerate(_BAD_GEOMETRY)])
def test_non_finite_or_zero_geometry_is_refused_naming_the_key(
        tmp_path: Path, run_cli: Any, shape: str, environment: str, extra: str,
        key: str) -> None:
    geometry = tmp_path / "geometry.yaml"
    geometry.write_text(_GEOMETRY.format(shape=shape, environment=environment, extra=extra))
    with pytest.raises(GeometryError) as info:
        load_geometry(geometry)
    assert f"contacts[0].{key}" in info.value.message
    assert info.value.path == str(geometry)
    result = run_cli("estimate", SAMPLES / "puma_ref.csv", "--geometry", geometry, "--json")
    line = assert_one_error_line(result, geometry)
    assert key in line
    assert result.stdout == ""


# ------------------------------------------------------------------------------------------
# Non-finite numbers on the command line


@pytest.mark.parametrize("option", [["--sigma", "nan"], ["--sigma", "inf"],
                                    ["--f-scale", "nan", "--loss", "huber"],
                                    ["--start", "nan"], ["--end", "-inf"]])
def test_non_finite_options_are_refused(run_cli: Any, option: list[str]) -> None:
    result = run_cli("estimate", SAMPLES / "puma_ref.csv", "--geometry", TRUE_GEOMETRY,
                     "--json", *option)
    assert result.exit_code in (1, 2), result
    assert "Traceback" not in result.stderr and result.stdout == ""
    if result.exit_code == 1:
        assert len(result.stderr.splitlines()) == 1
    else:  # click's usage error: usage line, hint, and one Error line naming the option
        errors = [line for line in result.stderr.splitlines() if line.startswith("Error:")]
        assert len(errors) == 1 and option[0] in errors[0]


def test_require_std_nan_is_a_usage_error(run_cli: Any) -> None:
    result = run_cli("estimate", SAMPLES / "puma_ref.csv", "--geometry", TRUE_GEOMETRY,
                     "--require-std", "nan")
    assert result.exit_code == 2, result


def test_end_inf_means_to_the_end(run_cli: Any) -> None:
    bounded = run_cli("estimate", SAMPLES / "puma_ref.csv", "--geometry", TRUE_GEOMETRY,
                      "--json", "--end", "inf")
    assert bounded.exit_code == 0, bounded
    assert strict_json(bounded.stdout)["results"][0]["samples_used"] == 1200
