"""Reported calibration std against the Monte Carlo spread (seeded PUMA experiment, conftest.py).

Every free parameter the data (with a reference) determine must have z-scores, (estimate - truth)
/ reported std, whose spread over seeded runs is 1 within the chi-square sampling tolerance of the
number of runs.  The joint noise is large for the sample count (bias of the in-plane offset and
tilt ~8 std before the errors-in-variables correction), so that the correction matters: the
earlier std, which kept 15 % of the bias as uncertainty, gave a spread of 0.64-0.66 here.

Speed: the noise-free sessions are simulated once (the simulator's Newton solve per sample is the
slow part) and every run adds its own seeded joint noise to the logged values, the simulator's
noise model (independent Gaussian on every joint, every sample).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions, calibrate
from lcest.calib.problem import ReferencePoint
from lcest.calib.sessions import session_from_joint_log
from scipy.stats import chi2

from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

from .conftest import CONFIGS, PumaExperiment, session_truth
from .test_bias import true_offsets

NOISE_DEG = 0.15
SAMPLES = 1000
RUNS = 50
REFERENCE_STD = 0.002  # m, per axis; the reference is the true point plus this much noise
#: Two-sided level of each spread check: 16 checks (4 shape parameters, 4 x 3 contact-point
#: axes) at 0.1 % each keep a correct std inside the bounds with ~98 % probability.
LEVEL = 1e-3


@dataclass
class MonteCarlo:
    labels: list[str]
    held: list[bool]
    shape_z: np.ndarray  # (runs, shape parameters)
    shape_error: np.ndarray  # (runs, shape parameters), parameter units
    shape_std: np.ndarray  # reported std, same shape
    shape_bias: np.ndarray
    point_z: np.ndarray  # (runs, logs, 3) contact points per world axis


def monte_carlo(
    experiment: PumaExperiment, runs: int, samples: int, noise_deg: float, seed: int,
    options: CalibrationOptions | None = None,
) -> MonteCarlo:
    """``runs`` seeded calibrations of the four conftest sessions with a noisy reference
    (``options``: the defaults without leave-one-out)."""
    options = options or CalibrationOptions(leave_one_out=False)
    true = load_geometry(experiment.true_yaml)
    ruler = load_geometry(experiment.ruler_yaml)
    clean, stamps, names, points = [], [], [], []
    for k in range(len(CONFIGS)):
        truth = truth_from_dict({"lcest": 1, "sessions": [session_truth(k)]})
        sim = simulate(true, truth, SimulationOptions(samples=samples, noise_deg=0.0, seed=k))
        clean.append(sim.clean_position)
        stamps.append(sim.stamps_ns)
        names.append(sim.joint_names)
        points.append(np.asarray(sim.environment.point, dtype=np.float64))
    rng = np.random.default_rng(seed)
    z, error, std, bias, point_z = [], [], [], [], []
    labels: list[str] = []
    held: list[bool] = []
    for _ in range(runs):
        sessions = []
        for k in range(len(CONFIGS)):
            noisy = clean[k] + rng.normal(size=clean[k].shape) * math.radians(noise_deg)
            log = JointLog(stamps[k], names[k], noisy, None, None,
                           LogSource(path=f"u{k}", format="csv"))
            sessions.append(session_from_joint_log(log, ruler, name=f"u{k}"))
        measured = points[-1] + rng.normal(size=3) * REFERENCE_STD
        refs = [ReferencePoint(f"u{len(CONFIGS) - 1}", "forearm_edge", measured, REFERENCE_STD)]
        result = calibrate(ruler.contacts, sessions, refs, options)
        offsets = np.array([p.offset for p in result.parameters])
        stds = np.array([p.std for p in result.parameters])
        e = offsets - true_offsets(result.shapes[0])
        error.append(e)
        std.append(stds)
        z.append(e / stds)
        bias.append([p.bias for p in result.parameters])
        point_z.append([(lg.after - p) / lg.after_std for lg, p in zip(result.logs, points)])
        labels = [p.label for p in result.parameters]
        held = [p.held for p in result.parameters]
    return MonteCarlo(labels, held, np.array(z), np.array(error), np.array(std), np.array(bias),
                      np.array(point_z))


def spread_bounds(runs: int, level: float = LEVEL) -> tuple[float, float]:
    """Two-sided bounds on the sample sd of ``runs`` unit-variance values (chi-square, runs - 1)."""
    dof = runs - 1
    return (math.sqrt(chi2.ppf(level / 2, dof) / dof), math.sqrt(chi2.ppf(1 - level / 2, dof) / dof))


pytestmark = pytest.mark.slow  # ~10-20 s: 50 calibrations of 4 x 1000 samples


@pytest.fixture(scope="module")
def runs(puma_experiment: PumaExperiment) -> MonteCarlo:
    return monte_carlo(puma_experiment, RUNS, SAMPLES, NOISE_DEG, seed=20261217)


def test_the_setting_is_one_where_the_correction_matters(runs: MonteCarlo) -> None:
    # in-plane offset (point.x) and tilt (direction.x): biased by many std before the correction
    # (median 5.4 and 4.6 std in the whitened fit, calib.whitening; more in the plain one)
    ratio = np.median(np.abs(runs.shape_bias) / runs.shape_std, axis=0)
    assert ratio[0] > 4.0 and ratio[2] > 4.0, ratio
    assert not any(runs.held)  # the reference determines the out-of-plane offset


def test_z_score_spread_of_every_free_parameter_is_one(runs: MonteCarlo) -> None:
    low, high = spread_bounds(RUNS)
    spread = np.std(runs.shape_z, axis=0, ddof=1)
    for label, s in zip(runs.labels, spread):
        assert low < s < high, (label, s, (low, high))
    points = np.std(runs.point_z, axis=0, ddof=1)
    assert np.all((low < points) & (points < high)), (points, (low, high))


def test_corrected_estimates_are_unbiased_to_second_order(runs: MonteCarlo) -> None:
    # The mean error is within 3.3 standard errors (the 0.1 % level) plus what the second-order
    # formula leaves at this noise: ~6 % of the bias at 0.15 deg, growing as sigma_q^2 (2.5 % at
    # 0.1 deg, 0.1 % at the 0.02 deg of the sample logs), not a variance.
    mean_error = np.mean(runs.shape_error, axis=0)
    reach = 3.3 * np.std(runs.shape_error, axis=0, ddof=1) / math.sqrt(RUNS)
    left = 0.1 * np.abs(np.mean(runs.shape_bias, axis=0))
    assert np.all(np.abs(mean_error) < reach + left), (mean_error, reach, left)


def test_reported_std_matches_the_spread(runs: MonteCarlo) -> None:
    # the same check in physical units: mean reported std against the empirical spread
    low, high = spread_bounds(RUNS)
    spread = np.std(runs.shape_error, axis=0, ddof=1)
    reported = np.mean(runs.shape_std, axis=0)
    assert np.all((low < spread / reported) & (spread / reported < high)), spread / reported


@pytest.fixture(scope="module")
def plain_runs(puma_experiment: PumaExperiment) -> MonteCarlo:
    """test_uncertainty's Monte Carlo (the same seed: the same noise draws) without whitening."""
    return monte_carlo(puma_experiment, RUNS, SAMPLES, NOISE_DEG, seed=20261217,
                       options=CalibrationOptions(leave_one_out=False, whiten=False))


@pytest.mark.slow
def test_whitened_spread_is_not_larger_than_the_plain_one(
    runs: MonteCarlo, plain_runs: MonteCarlo
) -> None:
    """On the same 50 noise draws: the whitened estimates spread less on the parameters the
    weighting helps (in-plane offset and tilts: measured 0.87-0.91 of the plain spread) and not
    more on any (the out-of-plane offset is set by the reference, 1.00).  The whitened std
    matches its spread in both directions: test_uncertainty's checks run on the default, whitened
    calibration."""
    white = np.std(runs.shape_error, axis=0, ddof=1)
    plain = np.std(plain_runs.shape_error, axis=0, ddof=1)
    ratio = white / plain
    assert np.all(ratio < 1.03), (runs.labels, ratio)
    assert np.sum(ratio < 0.95) >= 2, (runs.labels, ratio)
