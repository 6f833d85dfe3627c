"""``lcest calibrate`` end to end: CSV logs on disk, the real entry point, files it writes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from .conftest import PumaExperiment


@pytest.fixture(scope="module")
def logs(puma_experiment: PumaExperiment, tmp_path_factory: pytest.TempPathFactory) -> Path:
    from lcest.simulate import write_simulated

    folder = tmp_path_factory.mktemp("calib_cli")
    for name, sim in zip(puma_experiment.names, puma_experiment.simulated):
        write_simulated(sim, folder / f"{name}.csv")  # type: ignore[arg-type]
    (folder / "ruler.yaml").write_text(puma_experiment.ruler_yaml.read_text())
    point = puma_experiment.truth_points[3].tolist()
    (folder / "ref.yaml").write_text(
        f"lcest: 1\nreferences:\n  - log: session3.csv\n    point: {point}\n    std: 0.002\n"
    )
    return folder


def csvs(folder: Path) -> list[str]:
    return [str(folder / f"session{k}.csv") for k in range(4)]


def test_calibrate_writes_a_geometry_estimate_reproduces(
    logs: Path, run_cli: object, puma_experiment: PumaExperiment, tmp_path: Path
) -> None:
    out = tmp_path / "calibrated.yaml"
    report = tmp_path / "report"
    result = run_cli(  # type: ignore[operator]
        *["calibrate", *csvs(logs), "--geometry", str(logs / "ruler.yaml"), "--reference",
         str(logs / "ref.yaml"), "-o", str(out), "--report", str(report), "--no-leave-one-out"]
    )
    assert result.exit_code == 0, result.stderr
    assert "calibration converged" in result.stdout
    assert "forearm_edge.point.x" in result.stdout and "refined" in result.stdout
    document = yaml.safe_load(out.read_text())
    contact = document["contacts"][0]
    assert contact["held_at_prior"] == []
    assert set(contact["std"]) == {"point", "direction_deg"}
    assert contact["provenance"]["logs"] == csvs(logs)
    assert contact["provenance"]["references"] == str(logs / "ref.yaml")
    calibrated = json.loads((report / "report.json").read_text())
    after = {item["log"]: np.array(item["after"]) for item in calibrated["logs"]}
    # the calibrated file is a valid geometry: estimate with it finds the calibrated points
    estimate = run_cli(*["estimate", *csvs(logs), "--geometry", str(out), "--json"])  # type: ignore[operator]
    assert estimate.exit_code == 0, estimate.stderr
    for item in json.loads(estimate.stdout)["results"]:
        position = np.array(item["contacts"][0]["position"])
        assert np.linalg.norm(position - after[item["log"]]) < 2e-4
    for k, item in enumerate(calibrated["logs"]):
        assert np.linalg.norm(np.array(item["after"]) - puma_experiment.truth_points[k]) < 0.004


def test_named_free_parameter_that_is_undetermined_exits_3_with_output(
    logs: Path, run_cli: object, tmp_path: Path
) -> None:
    out = tmp_path / "calibrated.yaml"
    result = run_cli(  # type: ignore[operator]
        *["calibrate", *csvs(logs), "--geometry", str(logs / "ruler.yaml"), "-o", str(out),
         "--free", "point,direction", "--json", "--no-leave-one-out"]
    )
    assert result.exit_code == 3
    assert "quality gate failed" in result.stderr and "forearm_edge.point.y" in result.stderr
    document = json.loads(result.stdout)["calibration"]
    assert document["held_at_prior"] == ["forearm_edge.point.y"]
    assert "joint 2/3 axis" in document["undetermined"][0]["words"]
    held = yaml.safe_load(out.read_text())["contacts"][0]["held_at_prior"]
    assert held[0]["parameter"] == "point.y"
    assert "confounded" in held[0]["reason"]


def test_default_free_set_holds_without_failing(logs: Path, run_cli: object, tmp_path: Path) -> None:
    result = run_cli(  # type: ignore[operator]
        *["calibrate", *csvs(logs)[:3], "--geometry", str(logs / "ruler.yaml"), "-o",
         str(tmp_path / "c.yaml")]
    )
    assert result.exit_code == 0, result.stderr
    assert "not determined: link3 edge offset along y" in result.stdout
    assert "LOO mm" in result.stdout


@pytest.mark.parametrize(
    ("reference", "message"),
    [
        ("lcest: 1\nreferences:\n  - log: session3.csv\n    pont: [0, 0, 0]\n    std: 0.002\n",
         "references[0].pont: unknown key"),
        ("lcest: 1\nreferences:\n  - log: nowhere.csv\n    point: [0, 0, 0]\n    std: 0.002\n",
         "'nowhere.csv' is not one of the calibrated logs"),
        ("lcest: 1\nreferences:\n  - log: session3.csv\n    point: [0, 0]\n    std: 0.002\n",
         "references[0].point: expected 3 finite numbers"),
        ("lcest: 1\nreferences:\n  - log: session3.csv\n    point: [0, 0, 0]\n    std: -1\n",
         "references[0].std: expected a positive number"),
    ],
)
def test_bad_reference_file_is_one_line_exit_1(
    logs: Path, run_cli: object, tmp_path: Path, reference: str, message: str
) -> None:
    ref = tmp_path / "ref.yaml"
    ref.write_text(reference)
    out = tmp_path / "c.yaml"
    result = run_cli(  # type: ignore[operator]
        *["calibrate", *csvs(logs), "--geometry", str(logs / "ruler.yaml"), "--reference",
         str(ref), "-o", str(out)]
    )
    assert result.exit_code == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"lcest: error: {ref}: ")
    assert message in lines[0]
    assert not out.exists()


def test_urdf_out_needs_joint_offsets(logs: Path, run_cli: object, tmp_path: Path) -> None:
    result = run_cli(  # type: ignore[operator]
        *["calibrate", *csvs(logs), "--geometry", str(logs / "ruler.yaml"), "-o",
         str(tmp_path / "c.yaml"), "--urdf-out", str(tmp_path / "r.urdf")]
    )
    assert result.exit_code == 2
    assert "--urdf-out needs --joint-offsets" in result.stderr


def test_unknown_free_name_is_exit_1(logs: Path, run_cli: object, tmp_path: Path) -> None:
    result = run_cli(  # type: ignore[operator]
        *["calibrate", *csvs(logs)[:2], "--geometry", str(logs / "ruler.yaml"), "-o",
         str(tmp_path / "c.yaml"), "--free", "radius"]
    )
    assert result.exit_code == 1
    assert "'radius' is not a parameter of an edge" in result.stderr


def test_joint_offsets_write_a_urdf_the_calibrated_geometry_uses(
    logs: Path, run_cli: object, tmp_path: Path
) -> None:
    out = tmp_path / "calibrated.yaml"
    urdf = tmp_path / "corrected.urdf"
    result = run_cli(  # type: ignore[operator]
        *["calibrate", *csvs(logs)[:3], "--geometry", str(logs / "ruler.yaml"), "-o", str(out),
          "--joint-offsets", "--urdf-out", str(urdf), "--no-leave-one-out", "--json"]
    )
    assert result.exit_code == 0, result.stderr
    offsets = json.loads(result.stdout)["calibration"]["joint_offsets"]
    assert set(offsets) == {"joint1", "joint2", "joint3"}
    assert urdf.read_text().startswith("<?xml")
    from lcest.geometry import load_geometry

    calibrated = load_geometry(out)
    assert calibrated.robot_path == urdf.resolve()
    assert "gauge" in json.dumps(json.loads(result.stdout)["calibration"]["gauges"])


def test_a_log_at_rest_fails_the_gate_but_keeps_the_output(
    logs: Path, run_cli: object, tmp_path: Path
) -> None:
    """Robot at rest: its contact point is undetermined, so calibrate exits 3 (output written)."""
    moving = (logs / "session0.csv").read_text().splitlines()
    header, first = moving[0], moving[1].split(",")
    rng = np.random.default_rng(8)
    rows = [header]
    for k in range(400):
        values = np.array([float(v) for v in first[1:]]) + rng.normal(0, np.deg2rad(0.02), 6)
        rows.append(",".join([f"{1700000000 + k * 0.01:.9f}", *map(repr, values.tolist())]))
    rest = tmp_path / "rest.csv"
    rest.write_text("\n".join(rows) + "\n")
    out = tmp_path / "calibrated.yaml"
    result = run_cli(  # type: ignore[operator]
        "calibrate", rest, *csvs(logs)[:2], "--geometry", str(logs / "ruler.yaml"),
        "-o", str(out), "--no-leave-one-out",
    )
    assert result.exit_code == 3, result
    assert "rest.csv" in result.stderr and "quality gate failed" in result.stderr
    assert out.is_file()
    # one short line naming the log once; the log is left out, so no kilometre "moved"
    (line,) = [line for line in result.stderr.splitlines() if "quality gate failed" in line]
    assert line.count("rest.csv") == 1 and "did not move" in line and "left out" in line
    assert "rest.csv" not in result.stdout.split("log ", 1)[1].split("\n\n")[0]
    # exit 3 never says converged: the geometry file's provenance and the JSON agree
    provenance = yaml.safe_load(out.read_text())["contacts"][0]["provenance"]
    assert provenance["converged"] is False
    assert provenance["quality_gate"]["passed"] is False
    assert any("rest.csv" in r for r in provenance["quality_gate"]["reasons"])
    as_json = run_cli(  # type: ignore[operator]
        "calibrate", rest, *csvs(logs)[:2], "--geometry", str(logs / "ruler.yaml"),
        "-o", str(tmp_path / "again.yaml"), "--no-leave-one-out", "--json",
    )
    assert as_json.exit_code == 3
    calibration = json.loads(as_json.stdout)["calibration"]
    assert calibration["converged"] is False and calibration["status"] > 0
    assert [m["log"] for m in calibration["motionless"]] == [str(rest)]
    assert [item["log"] for item in json.loads(as_json.stdout)["logs"]] == csvs(logs)[:2]


def test_a_passing_calibration_says_converged_everywhere(
    logs: Path, run_cli: object, tmp_path: Path
) -> None:
    out = tmp_path / "calibrated.yaml"
    result = run_cli(  # type: ignore[operator]
        "calibrate", *csvs(logs), "--geometry", str(logs / "ruler.yaml"), "--reference",
        str(logs / "ref.yaml"), "-o", str(out), "--no-leave-one-out", "--json",
    )
    assert result.exit_code == 0, result.stderr
    # the gate is the document's (as estimate's): top level, beside calibration and logs
    assert json.loads(result.stdout)["quality_gate"] == {"passed": True, "reasons": []}
    assert json.loads(result.stdout)["calibration"]["converged"] is True
    assert yaml.safe_load(out.read_text())["contacts"][0]["provenance"]["converged"] is True


def test_no_log_moved_is_an_error(logs: Path, run_cli: object, tmp_path: Path) -> None:
    moving = (logs / "session0.csv").read_text().splitlines()
    rest = tmp_path / "still.csv"
    rest.write_text("\n".join([moving[0], *[",".join([f"{1700000000 + k * 0.01:.9f}",
                                                     *moving[1].split(",")[1:]])
                                           for k in range(50)]]) + "\n")
    out = tmp_path / "calibrated.yaml"
    result = run_cli(  # type: ignore[operator]
        "calibrate", rest, "--geometry", str(logs / "ruler.yaml"), "-o", str(out),
    )
    assert result.exit_code == 1, result
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("lcest: error:") and "no log moved the robot" in line
    assert not out.exists()


def test_f_scale_is_in_metres_like_estimates(logs: Path, run_cli: object, tmp_path: Path) -> None:
    """``--f-scale M`` is metres: at half the noise sigma most samples are down-weighted
    (Huber weight < 1/2 beyond 2 f_scale: about 60 % of two-component Gaussian residuals), at
    ten sigma almost none; read as sigmas, 0.5 sigma in metres would down-weight every sample."""
    plain = run_cli(  # type: ignore[operator]
        "calibrate", *csvs(logs)[:2], "--geometry", str(logs / "ruler.yaml"),
        "-o", str(tmp_path / "plain.yaml"), "--no-leave-one-out", "--json")
    sigma = json.loads(plain.stdout)["calibration"]["sigma"]["forearm_edge"]

    def downweighted(f_scale: float) -> float:
        result = run_cli(  # type: ignore[operator]
            "calibrate", *csvs(logs)[:2], "--geometry", str(logs / "ruler.yaml"),
            "-o", str(tmp_path / "robust.yaml"), "--no-leave-one-out", "--json",
            "--loss", "huber", "--f-scale", repr(f_scale))
        assert result.exit_code in (0, 3), result
        items = json.loads(result.stdout)["logs"]
        return sum(i["downweighted"] for i in items) / sum(i["samples"] for i in items)

    assert 0.4 < downweighted(0.5 * sigma) < 0.8
    assert downweighted(10 * sigma) < 0.01
