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


@pytest.mark.parametrize("loss", ["huber", "cauchy"])
def test_per_row_loss_is_scipys_loss_at_each_rows_scale(loss: str) -> None:
    """calibrate's robust loss (metres converted to each contact's sigma, priors at 3 of their
    std) is scipy's own: on rows of one scale the fit equals least_squares(loss, f_scale), and
    with two contacts of different sigma each block is fitted at its own scale."""
    from types import SimpleNamespace

    from lcest.calib.calibrate import _scipy_loss
    from scipy.optimize import least_squares

    rng = np.random.default_rng(4)
    design = rng.normal(size=(200, 3))
    data = design @ np.array([1.0, -2.0, 0.5]) + rng.normal(0, 0.1, 200)
    data[:15] += rng.normal(0, 5.0, 15)  # outliers

    def fun(x: np.ndarray) -> np.ndarray:
        return (design @ x - data) / 0.1  # whitened by sigma 0.1, as calibrate's rows are

    block = SimpleNamespace(rows=slice(0, 200), contact=0)
    problem = SimpleNamespace(rows=200, blocks=[block], sigmas=np.array([0.1]))
    mine = least_squares(fun, np.zeros(3), loss=_scipy_loss(problem, loss, 0.25))  # type: ignore[arg-type]
    scipy = least_squares(fun, np.zeros(3), loss=loss, f_scale=2.5)  # 0.25 m / 0.1 m sigmas
    np.testing.assert_allclose(mine.x, scipy.x, rtol=1e-6, atol=1e-9)
    # two contacts: the second block's sigma is ten times larger, so 0.25 m is 0.25 sigmas there
    blocks = [SimpleNamespace(rows=slice(0, 100), contact=0),
              SimpleNamespace(rows=slice(100, 200), contact=1)]
    split = SimpleNamespace(rows=200, blocks=blocks, sigmas=np.array([0.1, 1.0]))
    z = rng.uniform(0.0, 20.0, 200)
    rho = _scipy_loss(split, loss, 0.25)(z)  # type: ignore[arg-type]
    assert rho.shape == (3, 200)
    c2 = np.r_[np.full(100, 2.5**2), np.full(100, 0.25**2)]
    expected = {"huber": np.where(z <= c2, z, 2 * np.sqrt(z * c2) - c2),
                "cauchy": c2 * np.log1p(z / c2)}[loss]
    np.testing.assert_allclose(rho[0], expected, rtol=1e-12)
    # and its derivatives in z are the value's (central differences)
    step = 1e-6
    up = _scipy_loss(split, loss, 0.25)(z + step)  # type: ignore[arg-type]
    down = _scipy_loss(split, loss, 0.25)(z - step)  # type: ignore[arg-type]
    smooth = np.abs(z - c2) > 1e-3  # Huber's second derivative jumps at the scale
    np.testing.assert_allclose(((up[0] - down[0]) / (2 * step))[smooth], rho[1][smooth], rtol=1e-5)
    np.testing.assert_allclose(((up[1] - down[1]) / (2 * step))[smooth], rho[2][smooth],
                               rtol=1e-4, atol=1e-9)
