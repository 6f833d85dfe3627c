"""Seeded PUMA 560 sessions of the paper's experiment, shared by the calibrate tests.

A link-3 forearm edge against an arm-rest point, four sessions at different joint-1 values and
elbow positions (each its own arm-rest point, touched at a different place along the edge), joint
2 swept and joint 3 keeping the contact, 0.02 deg joint noise.  The ruler geometry is 2.5 cm off
in-plane (link x), 1 cm out of plane (link y, the joint 2/3 axis) and 3 / 1.1 deg in direction.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

TRUE_POINT = np.array([0.06, -0.045, 0.0])
TRUE_DIRECTION = np.array([0.0, 0.0, 1.0])
RULER_POINT = [0.085, -0.035, 0.02]
RULER_DIRECTION = [0.0523, 0.02, 0.998]
NOISE_DEG = 0.02
SAMPLES = 1000
# (joint1, joint2, joint3) start configurations and where along the edge each session touches.
CONFIGS = [(0.0, -0.5, 2.6), (0.4, -0.3, 2.9), (-0.5, -0.6, 2.4), (0.9, -0.4, 2.7)]
ALONG = [0.12, 0.33, 0.2, 0.28]
SWEEP = 0.3

GEOMETRY = """lcest: 1
robot: puma560
contacts:
  - name: forearm_edge
    link: link3
    shape: {{type: edge, point: {point}, direction: {direction}}}
    environment: point
    prior: {{point: 0.03, direction_deg: 5}}
"""


def geometry_text(point: object, direction: object) -> str:
    return GEOMETRY.format(point=list(point), direction=list(direction))  # type: ignore[call-overload]


@dataclass
class PumaExperiment:
    folder: Path
    true_yaml: Path
    ruler_yaml: Path
    truth_points: list[np.ndarray]
    simulated: list[object]
    names: list[str]


def session_truth(k: int) -> dict[str, object]:
    j1, j2, j3 = CONFIGS[k]
    return {
        "name": f"session{k}",
        "environment": {"touch": {"along": ALONG[k]}},
        "motion": {
            "start": {"joint1": j1, "joint2": j2, "joint3": j3},
            "sweep": {"joint2": [-SWEEP, SWEEP]},
            "solve": ["joint3"],
        },
    }


@pytest.fixture(scope="session")
def puma_experiment(tmp_path_factory: pytest.TempPathFactory) -> PumaExperiment:
    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, simulate, truth_from_dict

    folder = tmp_path_factory.mktemp("puma")
    true_yaml = folder / "true.yaml"
    true_yaml.write_text(geometry_text(TRUE_POINT.tolist(), TRUE_DIRECTION.tolist()))
    ruler_yaml = folder / "ruler.yaml"
    ruler_yaml.write_text(geometry_text(RULER_POINT, RULER_DIRECTION))
    true = load_geometry(true_yaml)
    simulated, points, names = [], [], []
    for k in range(len(CONFIGS)):
        truth = truth_from_dict({"lcest": 1, "sessions": [session_truth(k)]})
        sim = simulate(true, truth, SimulationOptions(samples=SAMPLES, noise_deg=NOISE_DEG, seed=k))
        simulated.append(sim)
        points.append(np.asarray(sim.environment.point, dtype=np.float64))
        names.append(f"session{k}")
    return PumaExperiment(folder, true_yaml, ruler_yaml, points, simulated, names)


@pytest.fixture(scope="session")
def puma_sessions(puma_experiment: PumaExperiment) -> list[object]:
    """Calibration sessions (link poses from the built-in PUMA) for the four logs."""
    from lcest.calib.sessions import session_from_joint_log

    from lcest.geometry import load_geometry
    from lcest.jointlog import JointLog, LogSource

    ruler = load_geometry(puma_experiment.ruler_yaml)
    sessions = []
    for name, sim in zip(puma_experiment.names, puma_experiment.simulated):
        joint_log = JointLog(
            stamps_ns=sim.stamps_ns,  # type: ignore[attr-defined]
            joint_names=sim.joint_names,  # type: ignore[attr-defined]
            position=sim.position,  # type: ignore[attr-defined]
            velocity=None,
            effort=None,
            source=LogSource(path=name, format="csv"),
        )
        sessions.append(session_from_joint_log(joint_log, ruler, name=name))
    return sessions
