"""The efficient (weighted) closed form (lcest/linear.py with lcest/weights.py): seeded Monte Carlo
of its spread against the Cramer-Rao bound and of its std against its spread, both ways, and the
errors-in-variables correction of the weighted estimating equation at 1M samples.  The full
table (14 sessions, 200 runs each) is bench/bench_efficiency.py."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lcest.demo import samples_dir
from lcest.estimate import EstimateOptions, estimate_joint_log
from lcest.geometry import Geometry, load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulatedLog, SimulationOptions, load_truth, simulate

RUNS = 40
SAMPLES = 2000
NOISE_DEG = 0.02


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(samples_dir() / "puma_true.yaml")


def _session(geometry: Geometry, name: str, samples: int) -> SimulatedLog:
    truth = load_truth(samples_dir() / "puma_truth.yaml")
    return simulate(geometry, truth, SimulationOptions(samples=samples, noise_deg=0.0), session=name)


def _joint_log(sim: SimulatedLog, position: np.ndarray) -> JointLog:
    return JointLog(stamps_ns=sim.stamps_ns, joint_names=sim.joint_names, position=position,
                    velocity=None, effort=None, source=LogSource(path="mc", format="csv"))


def test_weighted_spread_reaches_the_bound_and_its_std_is_honest(geometry: Geometry) -> None:
    sim = _session(geometry, "c", SAMPLES)
    truth = np.asarray(sim.environment.point)
    rng = np.random.default_rng(77)
    errors, stds, bounds = [], [], []
    for _ in range(RUNS):
        q = sim.clean_position + rng.normal(size=sim.clean_position.shape) * math.radians(NOISE_DEG)
        contact = estimate_joint_log(_joint_log(sim, q), geometry,
                                     EstimateOptions(correct_bias=False)).contacts[0]
        assert contact.position is not None and contact.crlb_std is not None
        errors.append(contact.position - truth)
        stds.append(contact.std)
        bounds.append(contact.crlb_std)
    spread = np.array(errors).std(axis=0, ddof=1)
    # the spread of RUNS draws has a relative std of 1 / sqrt(2 (RUNS - 1)): within 3 of those
    tolerance = 3.0 / math.sqrt(2.0 * (RUNS - 1))
    ratio_bound = spread / np.mean(bounds, axis=0)
    ratio_std = np.mean(stds, axis=0) / spread
    assert np.all(np.abs(ratio_bound - 1.0) < tolerance), ratio_bound
    assert np.all(np.abs(ratio_std - 1.0) < tolerance), ratio_std
    # the bound is a bound: never above the reported (sandwich) std by more than its noise
    assert np.all(np.mean(bounds, axis=0) <= np.mean(stds, axis=0) * (1.0 + tolerance))


def test_bound_is_reported_in_json_and_null_without_weighting(geometry: Geometry) -> None:
    sim = _session(geometry, "b", 500)
    q = sim.clean_position + np.random.default_rng(3).normal(
        size=sim.clean_position.shape) * math.radians(NOISE_DEG)
    weighted = estimate_joint_log(_joint_log(sim, q), geometry).contacts[0].to_json()
    plain = estimate_joint_log(_joint_log(sim, q), geometry,
                               EstimateOptions(weighted=False)).contacts[0].to_json()
    assert len(weighted["crlb_std"]) == 3 and all(v > 0 for v in weighted["crlb_std"])
    assert plain["crlb_std"] is None


def test_weighted_bias_correction_is_unbiased_at_a_million_samples(geometry: Geometry) -> None:
    """At 1M samples and 0.1 deg the errors-in-variables bias is many std: the weighted estimate
    without the correction misses the truth by far more than its std, with it within 4 std."""
    sim = _session(geometry, "b", 1_000_000)
    truth = np.asarray(sim.environment.point)
    rng = np.random.default_rng(1_000_000)
    q = sim.clean_position + rng.normal(size=sim.clean_position.shape) * math.radians(0.1)
    joint_log = _joint_log(sim, q)
    corrected = estimate_joint_log(joint_log, geometry).contacts[0]
    raw = estimate_joint_log(joint_log, geometry, EstimateOptions(correct_bias=False)).contacts[0]
    assert corrected.bias_corrected and corrected.position is not None and raw.position is not None
    assert corrected.crlb_std is not None
    z_corrected = (corrected.position - truth) / corrected.std
    z_raw = (raw.position - truth) / raw.std
    assert np.max(np.abs(z_corrected)) < 4.0, z_corrected
    assert np.max(np.abs(z_raw)) > 8.0, z_raw


def test_a_first_epoch_that_does_not_determine_the_point_leaves_the_estimate_unbiased(
    geometry: Geometry, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A log that rests for its whole first weighting epoch, then sweeps: the rest cannot place
    the contact along the edge, so weights taken at that epoch's estimate sit at the wrong link
    point.  Measured before the fix (40 runs, epoch 2000 at rest + 2000 moving, 0.02 deg): the
    weighted estimate's spread 2.7x its reported bound, 1.28x the unweighted spread, and after the
    errors-in-variables correction 17 standard errors (-120 um along x) off the truth.  The
    estimate must stay unbiased and no less efficient than the unweighted form."""
    import lcest.linear

    epoch = 2000
    monkeypatch.setattr(lcest.linear, "WEIGHT_EPOCH", epoch)
    sim = _session(geometry, "b", 2000)
    truth = np.asarray(sim.environment.point)
    clean = np.vstack([np.repeat(sim.clean_position[:1], epoch, axis=0), sim.clean_position])
    stamps = np.arange(len(clean), dtype=np.int64) * 1_000_000 + sim.stamps_ns[0]
    rng = np.random.default_rng(9)
    errors: dict[bool, list[np.ndarray]] = {True: [], False: []}
    bounds = []
    for _ in range(RUNS):
        q = clean + rng.normal(size=clean.shape) * math.radians(NOISE_DEG)
        log = JointLog(stamps_ns=stamps, joint_names=sim.joint_names, position=q, velocity=None,
                       effort=None, source=LogSource(path="mc", format="csv"))
        for weighted in (True, False):
            contact = estimate_joint_log(log, geometry,
                                         EstimateOptions(weighted=weighted)).contacts[0]
            assert contact.position is not None
            errors[weighted].append(contact.position - truth)
            if weighted and contact.crlb_std is not None:
                bounds.append(contact.crlb_std)
    spread = {w: np.array(e).std(axis=0, ddof=1) for w, e in errors.items()}
    mean = np.array(errors[True]).mean(axis=0)
    assert np.all(np.abs(mean) < 4.0 * spread[True] / math.sqrt(RUNS)), mean
    tolerance = 3.0 / math.sqrt(2.0 * (RUNS - 1))
    assert np.all(spread[True] <= spread[False] * (1.0 + tolerance)), (spread[True], spread[False])
    if bounds:  # a bound reported is a bound this estimate reaches
        assert np.all(np.abs(spread[True] / np.mean(bounds, axis=0) - 1.0) < tolerance)


def test_a_stated_joint_noise_of_zero_reports_no_bound(geometry: Geometry) -> None:
    """Joint noise stated as zero (the library allows it; the CLI's --joint-noise refuses it)
    gives every sample the floor's weight: relative weights only, so no Cramer-Rao bound (it
    would claim nanometres), the same estimate as with no weights; a stated noise keeps its bound."""
    sim = _session(geometry, "b", 500)
    q = sim.clean_position + np.random.default_rng(4).normal(
        size=sim.clean_position.shape) * math.radians(NOISE_DEG)
    log = _joint_log(sim, q)
    zero = estimate_joint_log(log, geometry, EstimateOptions(joint_noise=0.0)).contacts[0]
    stated = estimate_joint_log(log, geometry, EstimateOptions(joint_noise=NOISE_DEG)).contacts[0]
    assert zero.crlb_std is None
    assert stated.crlb_std is not None and np.all(stated.crlb_std > 0.5 * stated.std)
    assert zero.position is not None and np.all(np.isfinite(zero.position))
