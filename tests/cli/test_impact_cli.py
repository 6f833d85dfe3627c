"""``lcest estimate --force/--urdf-out`` and ``lcest impact`` through the real CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

SAMPLES = Path(__file__).resolve().parents[2] / "sample_logs"
GEOMETRY = SAMPLES / "puma_true.yaml"
REF_TRUTH = np.array([0.660062975124, -0.19505, 0.712039984337])


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """An estimate report of puma_ref.csv made with --force 10 (run once for the module)."""
    from lcest.cli.main import main

    path = tmp_path_factory.mktemp("impact") / "est.json"
    with pytest.raises(SystemExit) as done:
        main(["-q", "estimate", str(SAMPLES / "puma_ref.csv"), "-g", str(GEOMETRY), "--force",
              "10", "-o", str(path)])
    assert done.value.code == 0
    return path


def test_estimate_force_adds_the_impact_object(report):
    contact = json.loads(report.read_text())["results"][0]["contacts"][0]
    impact = contact["impact"]
    assert impact["force_magnitude"] == pytest.approx(10.0)
    assert impact["force_direction_source"].startswith("normal to the edge")
    assert len(impact["jacobian"]) == 3 and all(len(row) == 6 for row in impact["jacobian"])
    jacobian, force = np.array(impact["jacobian"]), np.array(impact["force"])
    np.testing.assert_allclose(impact["torques"], jacobian.T @ force)
    assert impact["joint_names"] == [f"joint{i}" for i in range(1, 7)]
    assert impact["time"] == pytest.approx(11.99) and impact["sample"] == 1199
    error = impact["force_error"]
    assert error["confidence"] == 0.95 and 0 < error["rms"] < error["worst"] < 0.01


def test_impact_command_reproduces_the_paper_comparison(run_cli, report, tmp_path):
    """20 cm along the edge from the true point: tens of percent (the paper: over 50 %); the
    estimate's own 95 % uncertainty: well under 1 %."""
    from lcest.geometry import load_geometry

    impact = json.loads(report.read_text())["results"][0]["contacts"][0]["impact"]
    geometry = load_geometry(GEOMETRY)
    robot = geometry.require_robot()
    q = robot.q_from_joint_values(np.array([impact["joint_values"]]))
    rotation = robot.frame_poses("link3", q)[0][0]
    assumed = REF_TRUTH + 0.2 * rotation @ geometry.contacts[0].shape.direction
    args = ("impact", "-g", GEOMETRY, "--estimate", report,
            "--assumed", ",".join(repr(float(v)) for v in assumed))
    out = run_cli(*args, "--json")
    assert out.exit_code == 0, out
    found = json.loads(out.stdout)["impact"]
    assert 0.5 < found["force_error"] < 2.0
    assert found["offset"] == pytest.approx(0.2, abs=0.002)
    assert found["estimate"]["force_error"]["worst"] < 0.01
    text = run_cli(*args, "--force", "20")
    assert text.exit_code == 0, text
    assert "with the assumed point" in text.stdout and "position ellipsoid" in text.stdout
    assert "commanded       20 N" in text.stdout


def test_impact_refuses_bad_reports(run_cli, tmp_path):
    plain = tmp_path / "plain.json"
    done = run_cli("estimate", SAMPLES / "puma_ref.csv", "-g", GEOMETRY, "-o", plain)
    assert done.exit_code == 0, done
    for path, words in ((plain, "has no impact; make the report with lcest estimate --force"),
                        (tmp_path / "missing.json", "cannot read the estimate report"),
                        (SAMPLES / "puma_d.csv", "not a JSON estimate report")):
        out = run_cli("impact", "-g", GEOMETRY, "--estimate", path, "--assumed", "0.6,0,0.7")
        assert out.exit_code == 1, out
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("lcest: error: ") and words in lines[0]
    bad = run_cli("impact", "-g", GEOMETRY, "--estimate", plain, "--assumed", "0.6,0")
    assert bad.exit_code == 2 and "three" in bad.stderr


def test_impact_needs_one_log_contact(run_cli, tmp_path):
    two = tmp_path / "two.json"
    done = run_cli("estimate", SAMPLES / "puma_ref.csv", SAMPLES / "puma_d.csv", "-g", GEOMETRY,
                   "--force", "5", "-o", two)
    assert done.exit_code == 0, done
    out = run_cli("impact", "-g", GEOMETRY, "--estimate", two, "--assumed", "0.6,0,0.7")
    assert out.exit_code == 1 and "2 log contacts match" in out.stderr
    one = run_cli("impact", "-g", GEOMETRY, "--estimate", two, "--assumed", "0.6,0,0.7",
                  "--log", "puma_d.csv")
    assert one.exit_code == 0, one


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (("--force-direction", "0,0,1"), "need --force N"),
        (("--at", "3"), "need --force N"),
        (("--force", "-1"), "--force"),
        (("--force", "nan"), "--force"),
        (("--force", "5", "--force-direction", "0,0,0"), "zero vector"),
        (("--force", "5", "--force-direction", "1,2"), "three"),
        (("--urdf-out", "x.urdf", SAMPLES / "puma_d.csv"), "one LOG"),
        (("--dask", "tcp://127.0.0.1:1", "--jobs", "2"), "exclusive"),
    ],
)
def test_estimate_usage_errors(run_cli, args, words):
    out = run_cli("estimate", SAMPLES / "puma_ref.csv", "-g", GEOMETRY, *args)
    assert out.exit_code == 2, out
    assert words in out.stderr


def test_force_needs_a_direction_where_the_shape_has_no_normal(run_cli, tmp_path):
    (tmp_path / "g.yaml").write_text(
        "lcest: 1\nrobot: puma560\ncontacts:\n  - name: tip\n    link: link6\n"
        "    shape: {type: point, point: [0, 0, 0.1]}\n    environment: point\n"
    )
    out = run_cli("estimate", SAMPLES / "puma_ref.csv", "-g", tmp_path / "g.yaml", "--force", "5")
    assert out.exit_code == 2 and "tip define no contact normal" in out.stderr
    given = run_cli("estimate", SAMPLES / "puma_ref.csv", "-g", tmp_path / "g.yaml", "--force",
                    "5", "--force-direction", "0,0,-2", "--json")
    assert given.exit_code in (0, 3), given  # a point held still is not identifiable: exit 3
    impact = json.loads(given.stdout)["results"][0]["contacts"][0]["impact"]
    assert impact["force"] == pytest.approx([0.0, 0.0, -5.0])
    assert impact["force_error"] == {"confidence": 0.95, "worst": 0.0, "rms": 0.0,
                                     "worst_point": impact["point"]}


def test_urdf_out_writes_a_loadable_frame_and_nothing_on_failure(run_cli, tmp_path):
    import pinocchio as pin

    urdf = tmp_path / "robot.urdf"
    out = run_cli("estimate", SAMPLES / "puma_ref.csv", "-g", GEOMETRY, "--urdf-out", urdf)
    assert out.exit_code == 0, out
    text = urdf.read_text()
    assert "Corke's Robotics Toolbox" in text  # the packaged URDF's comment survives
    model = pin.buildModelFromUrdf(str(urdf))
    assert model.existFrame("contact_forearm_edge")
    broken = tmp_path / "broken.csv"
    broken.write_text("time,joint1\n0.0\n")
    again = tmp_path / "again.urdf"
    failed = run_cli("estimate", broken, "-g", GEOMETRY, "--urdf-out", again)
    assert failed.exit_code == 1 and not again.exists()
