"""Robust loss: outlier samples (large joint jumps) are down-weighted and counted per log."""

from __future__ import annotations

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions, calibrate
from lcest.calib.problem import ReferencePoint
from lcest.calib.sessions import session_from_joint_log

from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

from .conftest import CONFIGS, NOISE_DEG, PumaExperiment, session_truth

OUTLIERS = 0.03


@pytest.mark.slow
def test_robust_losses_count_outliers_and_keep_the_points(puma_experiment: PumaExperiment) -> None:
    true = load_geometry(puma_experiment.true_yaml)
    ruler = load_geometry(puma_experiment.ruler_yaml)
    sessions, truths, jumps = [], [], []
    for k in range(len(CONFIGS)):
        truth = truth_from_dict({"lcest": 1, "sessions": [session_truth(k)]})
        sim = simulate(true, truth, SimulationOptions(samples=500, noise_deg=NOISE_DEG, seed=50 + k,
                                                      outliers=OUTLIERS))
        log = JointLog(sim.stamps_ns, sim.joint_names, sim.position, None, None,
                       LogSource(path=f"out{k}", format="csv"))
        sessions.append(session_from_joint_log(log, ruler, name=f"out{k}"))
        truths.append(np.asarray(sim.environment.point))
        jumps.append(int(sim.outlier.sum()))
    refs = [ReferencePoint("out3", "forearm_edge", truths[3], 0.002)]
    plain = calibrate(ruler.contacts, sessions, refs, CalibrationOptions(leave_one_out=False))
    huber = calibrate(ruler.contacts, sessions, refs,
                      CalibrationOptions(loss="huber", leave_one_out=False))
    cauchy = calibrate(ruler.contacts, sessions, refs,
                       CalibrationOptions(loss="cauchy", leave_one_out=False))
    assert huber.converged and cauchy.converged
    assert all(log.downweighted == 0 for log in plain.logs)
    for log, count in zip(huber.logs, jumps):
        # 5-degree jumps move the edge by centimetres, far beyond 3 sigma; joint noise alone puts
        # about 1 % of the samples there
        assert count <= log.downweighted <= count + 0.01 * log.samples
    # The plain loss is dragged by centimetres; Huber's bounded influence helps, Cauchy's
    # redescending loss ignores the jumps.
    def worst(result: object) -> float:
        return max(float(np.linalg.norm(log.after - t))
                   for log, t in zip(result.logs, truths))  # type: ignore[attr-defined]

    assert worst(plain) > 0.01
    assert worst(huber) < 0.5 * worst(plain)
    assert worst(cauchy) < 0.002
