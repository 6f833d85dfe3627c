"""A probe point against planes (synthetic link poses): the tip is recovered, the planes too."""

from __future__ import annotations

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions, calibrate
from lcest.calib.problem import Session
from scipy.spatial.transform import Rotation

from lcest.shapes import ContactSpec, Point, Prior

TIP = np.array([0.02, -0.01, 0.15])  # true probe tip, link frame (m)
NOISE = 1e-4  # metres, added to the contact position along the plane normal


def session(name: str, normal: np.ndarray, offset: float, seed: int) -> Session:
    """Link poses that keep the tip on the plane n.x = offset while the link turns freely."""
    rng = np.random.default_rng(seed)
    n = 600
    rotations = Rotation.from_rotvec(rng.normal(scale=0.5, size=(n, 3))).as_matrix()
    normal = normal / np.linalg.norm(normal)
    # tip positions spread over the plane, plus noise along the normal
    basis = np.linalg.svd(normal[None])[2][1:]
    on_plane = offset * normal + rng.uniform(-0.1, 0.1, size=(n, 2)) @ basis
    tips = on_plane + rng.normal(scale=NOISE, size=(n, 1)) * normal
    translations = tips - np.einsum("nij,j->ni", rotations, TIP)
    return Session(name, {"probe": (rotations, translations)})


def test_probe_tip_and_planes_recovered_within_three_std() -> None:
    planes = [(np.array([0.0, 0.0, 1.0]), 0.7), (np.array([1.0, 0.2, 0.1]), 0.5),
              (np.array([0.0, 1.0, 0.3]), -0.2)]
    sessions = [session(f"plane{k}", n, h, seed=k) for k, (n, h) in enumerate(planes)]
    ruler = ContactSpec("probe", "link6", Point(point=TIP + np.array([0.004, -0.003, 0.006])),
                        "plane", prior=Prior(point=0.01))
    result = calibrate([ruler], sessions, [], CalibrationOptions(leave_one_out=False))
    assert result.converged
    assert not result.confounds
    for p, true_offset in zip(result.parameters, [-0.004, 0.003, -0.006]):
        assert abs(p.offset - true_offset) < 3 * p.std, p
        assert p.std < 1e-3
    for log, (normal, offset) in zip(result.logs, planes):
        unit = normal / np.linalg.norm(normal)
        fitted_normal, fitted_offset = log.after[:3], log.after[3]
        sign = np.sign(fitted_normal @ unit)
        assert np.degrees(np.arccos(min(1.0, abs(fitted_normal @ unit)))) < 0.1
        assert abs(sign * fitted_offset - offset) < 1e-3
    assert result.sigmas["probe"] == pytest.approx(NOISE, rel=0.1)


@pytest.mark.slow
def test_reported_std_matches_the_spread_over_seeded_runs() -> None:
    """Monte Carlo: the errors of the tip, in units of the reported std, have unit spread."""
    planes = [(np.array([0.0, 0.0, 1.0]), 0.7), (np.array([1.0, 0.2, 0.1]), 0.5),
              (np.array([0.0, 1.0, 0.3]), -0.2)]
    ruler = ContactSpec("probe", "link6", Point(point=TIP + np.array([0.004, -0.003, 0.006])),
                        "plane", prior=Prior(point=0.01))
    z = []
    for run in range(25):
        sessions = [session(f"plane{k}", n, h, seed=100 * run + k)
                    for k, (n, h) in enumerate(planes)]
        result = calibrate([ruler], sessions, [], CalibrationOptions(leave_one_out=False))
        z.append([(p.offset - t) / p.std
                  for p, t in zip(result.parameters, [-0.004, 0.003, -0.006])])
    spread = np.std(np.asarray(z), axis=0)
    # 25 runs: the sample std of a unit normal is within about +-30 % at 95 %
    assert np.all(spread > 0.65) and np.all(spread < 1.4), spread
