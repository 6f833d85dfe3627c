"""A plane's identifiability is the motion's: the same log, the same verdict with the true and the
ruler geometry (a wrong geometry inflates the residuals, not the joint-noise jitter)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

GEOMETRY = """lcest: 1
robot: puma560
contacts:
  - name: probe
    link: link6
    shape: {{type: point, point: {point}}}
    environment: plane
"""
TRUE_TIP = [0.0, 0.0, 0.1]
RULER_TIP = [0.02, -0.015, 0.12]  # 3 cm off, as a ruler measures


def _log(tmp_path: Path, name: str, sweep: dict[str, list[float]]) -> Path:
    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, simulate, truth_from_dict, write_simulated

    true = tmp_path / "true.yaml"
    true.write_text(GEOMETRY.format(point=TRUE_TIP))
    truth = truth_from_dict({"lcest": 1, "sessions": [{
        "name": name, "environment": {"touch": {"normal": [0, 0, 1]}},
        "motion": {"start": {"joint1": 0.2, "joint2": 0.5, "joint3": -2.0, "joint5": 0.6},
                   "sweep": sweep, "solve": ["joint3"]}}]})
    sim = simulate(load_geometry(true), truth, SimulationOptions(samples=600, noise_deg=0.02, seed=3))
    return write_simulated(sim, tmp_path / f"{name}.csv")


def _verdicts(run_cli: Any, tmp_path: Path, log: Path) -> list[dict[str, Any]]:
    out = []
    for name, tip in (("true", TRUE_TIP), ("ruler", RULER_TIP)):
        geometry = tmp_path / f"{name}.yaml"
        geometry.write_text(GEOMETRY.format(point=tip))
        result = run_cli("estimate", log, "--geometry", geometry, "--json")
        assert result.exit_code in (0, 3), result
        (contact,) = json.loads(result.stdout)["results"][0]["contacts"]
        out.append(contact)
    return out


def test_a_small_sweep_is_identifiable_with_either_geometry(run_cli: Any, tmp_path: Path) -> None:
    """Spread ~4 mm rms against ~0.35 mm of joint-noise jitter: identifiable.  Against ten times
    the ruler geometry's rms residual (0.55 mm) it failed; the true geometry's passed."""
    log = _log(tmp_path, "small", {"joint1": [-0.1, 0.1], "joint5": [-0.08, 0.08]})
    true, ruler = _verdicts(run_cli, tmp_path, log)
    assert ruler["rms_residual"] > 1.5 * true["rms_residual"]  # the ruler geometry misfits
    assert true["identifiable"] is True and ruler["identifiable"] is True


def test_a_sweep_along_one_line_is_not_identifiable_with_either(run_cli: Any,
                                                               tmp_path: Path) -> None:
    """The tip slides along one line on the plane: the tilt across it is undetermined."""
    log = _log(tmp_path, "line", {"joint1": [-0.1, 0.1]})
    verdicts = _verdicts(run_cli, tmp_path, log)
    assert [v["identifiable"] for v in verdicts] == [False, False]


def test_a_motionless_log_is_not_identifiable(run_cli: Any, tmp_path: Path) -> None:
    moving = _log(tmp_path, "moving", {"joint1": [-0.1, 0.1], "joint5": [-0.08, 0.08]})
    header, first = moving.read_text().splitlines()[:2]
    rng = np.random.default_rng(5)
    values = np.array([float(v) for v in first.split(",")[1:]])
    rows = [header] + [
        ",".join([f"{1700000000 + k * 0.01:.9f}",
                  *map(repr, (values + rng.normal(0, np.deg2rad(0.02), values.size)).tolist())])
        for k in range(600)
    ]
    rest = tmp_path / "rest.csv"
    rest.write_text("\n".join(rows) + "\n")
    verdicts = _verdicts(run_cli, tmp_path, rest)
    assert [v["identifiable"] for v in verdicts] == [False, False]


@pytest.mark.parametrize("shape", [(5000, 1), (5000, 2)])
def test_white_scatter_ignores_a_smooth_misfit(shape: tuple[int, int]) -> None:
    """Von Neumann: the white part's std comes back within 3 % with a smooth wave ten times the
    noise on top; the plain rms is ten times off."""
    from lcest.linear import white_scatter

    rng = np.random.default_rng(1)
    noise = rng.normal(0.0, 1e-4, size=shape)
    wave = 1e-3 * np.sin(np.linspace(0.0, 6.0, shape[0]))[:, None]
    assert white_scatter(noise + wave) == pytest.approx(1e-4, rel=0.03)
    assert float(np.sqrt(np.mean((noise + wave) ** 2))) > 5e-4
