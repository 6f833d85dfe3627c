"""The "robot at rest" override of estimate (`lcest.estimate.mark_not_identifiable`): a solver
verdict of identifiable is overruled when no joint that moves the contact link moved.

A robot point against an environment point is identifiable for the solver from a single pose
("a robot point pins the environment point directly"), so an at-rest log reaches the override in
the batch path, the streamed path and the CLI's quality gate.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from lcest.formats.writers import write_log

from lcest.estimate import EstimateOptions, estimate_joint_log, estimate_log, link_poses, load_window
from lcest.geometry import load_geometry
from lcest.solve import solve_contact

#: A probe 10 cm out of the PUMA wrist (link 6) touching an environment point.
PROBE = (
    "lcest: 1\nrobot: puma560\ncontacts:\n"
    "  - {name: probe, link: link6, shape: {type: point, point: [0.0, 0.0, 0.1]},"
    " environment: point, prior: {point: 0.002}}\n"
)
NAMES = tuple(f"joint{i}" for i in range(1, 7))


def _at_rest_log(tmp_path: Path, samples: int = 500, noise_deg: float = 0.02) -> Path:
    rng = np.random.default_rng(8)
    still = np.tile([0.3, 0.4, -1.4, 0.0, 0.3, 0.0], (samples, 1))
    still = still + rng.normal(size=still.shape) * math.radians(noise_deg)
    stamps = 1_700_000_000_000_000_000 + np.arange(samples, dtype=np.int64) * 10_000_000
    path = tmp_path / "still.csv"
    write_log(path, stamps, NAMES, still, format="csv")
    return path


def test_at_rest_overrides_the_solvers_verdict(tmp_path: Path) -> None:
    geometry_file = tmp_path / "probe.yaml"
    geometry_file.write_text(PROBE)
    geometry = load_geometry(geometry_file)
    joint_log = load_window(_at_rest_log(tmp_path), EstimateOptions())
    spec = geometry.contacts[0]
    # the solver alone calls it identifiable, with a finite (sub-millimetre) std
    solver = solve_contact(spec, *link_poses(joint_log, geometry, spec))
    assert solver.identifiable and np.all(np.isfinite(solver.std))
    for contact in (
        estimate_joint_log(joint_log, geometry).contacts[0],
        estimate_log(joint_log.source.path, geometry).contacts[0],  # the streamed path
    ):
        assert not contact.identifiable
        assert contact.identifiability.startswith("not identifiable: the joints that move link6")
        assert "the robot was at rest" in contact.identifiability
        assert np.all(np.isinf(contact.std)) and math.isinf(contact.weak_std)
        assert np.all(np.isinf(contact.std_noise)) and np.all(np.isinf(contact.std_geometry))
        # the JSON says it with nulls, not numbers
        out = contact.to_json()
        assert out["identifiable"] is False and out["std"] == [None, None, None]
        assert out["std_noise"] == [None, None, None] and out["weak_std"] is None


def test_at_rest_fails_the_quality_gate_with_the_report_written(tmp_path: Path, run_cli) -> None:
    geometry_file = tmp_path / "probe.yaml"
    geometry_file.write_text(PROBE)
    report = tmp_path / "report.json"
    result = run_cli("estimate", _at_rest_log(tmp_path), "--geometry", geometry_file, "-o", report)
    assert result.exit_code == 3, result
    assert "the robot was at rest" in result.stdout
    # the warnings (text mode: on stderr) come first, the gate's line last
    assert result.stderr.splitlines()[-1].startswith("lcest: quality gate failed: ")
    assert report.is_file() and '"identifiable": false' in report.read_text()
