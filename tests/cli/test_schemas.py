"""Every JSON output of lcest validates against its published schema (lcest/schemas/*.json).

Outputs: estimate --json, -o REPORT.json, --report DIR/report.json, --jsonl lines (a failed log
among them), --follow lines (before and after the first estimate); calibrate --json and its
report.json; info --json.  The schemas are strict (unknown keys fail), so a field added to an
output without its schema fails here.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path

import jsonschema
import pytest

from lcest.schemas import SCHEMAS, load_schema
from tests.conftest import (
    FOREARM_CAPSULE,
    FOREARM_EDGE_GEOMETRY,
    FOREARM_FACE_AND_PROBE,
    invoke_cli,
)

SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"

#: Point, plane and line environments, linear pairs and a nonlinear one (the capsule).
GEOMETRY = FOREARM_EDGE_GEOMETRY + FOREARM_FACE_AND_PROBE + """\
  - name: probe_line
    link: link6
    shape: {type: point, point: [0.0, 0.0, 0.1]}
    environment: line
""" + FOREARM_CAPSULE


def _validator(name: str) -> jsonschema.Draft202012Validator:
    schema = load_schema(name)
    jsonschema.Draft202012Validator.check_schema(schema)
    return jsonschema.Draft202012Validator(schema)


def _valid(name: str, document: object) -> None:
    errors = sorted(_validator(name).iter_errors(document), key=lambda e: list(e.path))
    assert not errors, "; ".join(f"{list(e.path)}: {e.message}" for e in errors[:5])


@pytest.fixture(scope="module")
def geometry(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("schemas") / "geometry.yaml"
    path.write_text(GEOMETRY)
    return path


@pytest.fixture(scope="module")
def estimate_outputs(tmp_path_factory: pytest.TempPathFactory, geometry: Path) -> dict:
    """estimate --json, -o, --report and --jsonl of one sample log (one run each)."""
    folder = tmp_path_factory.mktemp("estimate_outputs")
    log = str(SAMPLES / "puma_ref.csv")

    def run(*args: object) -> tuple[int, str]:
        result = invoke_cli(*args)
        return result.exit_code, result.stdout

    report = folder / "report.json"
    code, stdout = run("estimate", log, "-g", geometry, "--json", "-o", report, "--report",
                       folder / "report")
    assert code == 3  # the line and the capsule are not identifiable from this motion
    missing = folder / "missing.csv"
    code_l, jsonl = run("estimate", log, str(missing), "-g", geometry, "--jsonl")
    assert code_l == 1  # one log failed
    return {
        "json": json.loads(stdout),
        "output": json.loads(report.read_text()),
        "report": json.loads((folder / "report" / "report.json").read_text()),
        "jsonl": [json.loads(line) for line in jsonl.splitlines()],
    }


def test_schema_command_prints_each_published_schema(run_cli) -> None:
    for name in SCHEMAS:
        result = run_cli("schema", name)
        assert result.exit_code == 0, result
        assert json.loads(result.stdout) == load_schema(name)
        assert load_schema(name)["$schema"].endswith("2020-12/schema")
    assert run_cli("schema", "plot").exit_code == 2


def test_estimate_document_kinds_validate_and_agree(estimate_outputs: dict) -> None:
    for kind in ("json", "output", "report"):
        _valid("estimate", estimate_outputs[kind])
    # one document, three places: the same keys and values (report.json included)
    assert estimate_outputs["output"] == estimate_outputs["json"]
    assert estimate_outputs["report"] == estimate_outputs["json"]
    gate = estimate_outputs["json"]["quality_gate"]
    assert gate["passed"] is False
    assert {r.split(": ")[1] for r in gate["reasons"]} >= {"probe_line", "forearm_capsule"}
    contacts = {c["name"]: c for c in estimate_outputs["json"]["results"][0]["contacts"]}
    assert set(contacts) == {"forearm_edge", "forearm_face", "probe", "probe_line",
                             "forearm_capsule"}
    assert "plane" in contacts["probe"] and "line" in contacts["probe_line"]
    # undetermined is null (not a string, not a huge number)
    assert None in contacts["forearm_capsule"]["std"]
    assert None in contacts["forearm_face"]["std"]  # the face's normal hardly tilted
    # a note that is absent is null, never ""
    assert all(c["bias_note"] is None or c["bias_note"] for c in contacts.values())


def test_jsonl_lines_validate_including_a_failed_log(estimate_outputs: dict) -> None:
    lines = estimate_outputs["jsonl"]
    assert len(lines) == 2
    for line in lines:
        _valid("estimate", line)
        assert line["lcest"] == 1
    assert lines[1]["error"] and lines[1]["contacts"] == []
    # a record is a document's result plus the version key
    record = {k: v for k, v in lines[0].items() if k != "lcest"}
    assert record["contacts"] == estimate_outputs["json"]["results"][0]["contacts"]


def test_follow_lines_validate_before_and_after_the_first_estimate(run_cli, geometry) -> None:
    rows = (SAMPLES / "puma_ref.csv").read_text().splitlines()
    result = run_cli("estimate", "--follow", "-", "-g", geometry, "--contact", "probe",
                     "--every", "2", stdin="\n".join(rows[:41]) + "\n")
    lines = [json.loads(line) for line in result.stdout.splitlines()]
    assert lines and result.exit_code in (0, 3), result
    for line in lines:
        _valid("estimate", line)
    first, last = lines[0]["contacts"][0], lines[-1]["contacts"][0]
    assert first["std"] is None and first["note"]  # too few samples for a plane yet
    assert first["crlb_std"] is None
    assert last["std"] is not None and "plane" in last
    # the weighted plane's bound beside its std, as batch gives it
    assert last["crlb_std"] is not None and len(last["crlb_std"]) == len(last["std"])
    assert lines[-1]["final"] is True and "dropped" in lines[-1]
    # the same null semantics as batch: no note is null, not ""
    assert last["bias_note"] is None or last["bias_note"]


def test_schemas_are_strict(estimate_outputs: dict) -> None:
    document = copy.deepcopy(estimate_outputs["json"])
    document["results"][0]["contacts"][0]["surprise"] = 1
    with pytest.raises(jsonschema.ValidationError):
        _validator("estimate").validate(document)
    document = copy.deepcopy(estimate_outputs["json"])
    del document["quality_gate"]
    with pytest.raises(jsonschema.ValidationError):
        _validator("estimate").validate(document)
    document = copy.deepcopy(estimate_outputs["json"])
    document["results"][0]["contacts"][0]["std"][0] = "undetermined"
    with pytest.raises(jsonschema.ValidationError):
        _validator("estimate").validate(document)


def test_calibrate_json_and_report_json_are_one_document(run_cli, tmp_path: Path) -> None:
    logs = [str(SAMPLES / name) for name in ("puma_ref.csv", "puma_b.bag", "puma_d.csv")]
    out = tmp_path / "cal.yaml"
    result = run_cli("calibrate", *logs, "-g", SAMPLES / "puma_ruler.yaml", "--reference",
                     SAMPLES / "puma_reference.yaml", "-o", out, "--report", tmp_path / "rep",
                     "--json")
    assert result.exit_code == 0, result
    document = json.loads(result.stdout)
    _valid("calibrate", document)
    report = json.loads((tmp_path / "rep" / "report.json").read_text())
    _valid("calibrate", report)
    assert report == document
    assert document["quality_gate"] == {"passed": True, "reasons": []}
    assert document["calibration"]["output"] == str(out)
    statuses = {p["status"] for p in document["calibration"]["parameters"]}
    assert statuses <= {"refined", "held at prior", "fixed"} or any(
        s.startswith("refined (combination held: ") for s in statuses)
    assert any(item["leave_one_out"] for item in document["logs"])
    assert any(item["reference"] for item in document["logs"])
    bad = copy.deepcopy(document)
    bad["calibration"]["sigmas"] = {}
    with pytest.raises(jsonschema.ValidationError):
        _validator("calibrate").validate(bad)


def test_info_json_validates_for_each_format(run_cli) -> None:
    logs = [SAMPLES / name for name in ("puma_ref.csv", "puma_b.bag", "puma_c_ros2",
                                        "puma_e.mcap")]
    result = run_cli("info", *logs, "--json")
    assert result.exit_code == 0, result
    document = json.loads(result.stdout)
    _valid("info", document)
    assert len(document["logs"]) == 4


def test_segmented_estimate_validates(run_cli) -> None:
    result = run_cli("estimate", SAMPLES / "puma_ref.csv", "-g", SAMPLES / "puma_true.yaml",
                     "--segments", "auto", "--json")
    assert result.exit_code == 0, result
    document = json.loads(result.stdout)
    _valid("estimate", document)
    assert document["results"][0]["episode"]["samples"] == 1200
