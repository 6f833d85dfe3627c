"""The errors-in-variables correction of estimate (lcest.eiv): seeded Monte Carlo on a PUMA sample
session, with the true and with the ruler-measured geometry (whose misfit must not be counted as
joint noise), no harm without noise, a reservoir that ignores chunking, and the report."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest
from lcest.formats.writers import write_log

from lcest.demo import samples_dir
from lcest.eiv import RESERVOIR_SIZE, SampleReservoir
from lcest.estimate import EstimateOptions, estimate_joint_log, estimate_log, load_window
from lcest.geometry import Geometry, load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.linear import NO_JOINT_VALUES, LinearAccumulator
from lcest.report import format_estimates
from lcest.results import ContactEstimate
from lcest.simulate import SimulatedLog, SimulationOptions, load_truth, simulate

#: Session b of the sample logs, where the bias is largest.  The bias grows like sigma_q^2 and the
#: std like sigma_q / sqrt(N): 0.05 deg at 100k samples gives the bias/std ratio of 0.02 deg at
#: 625k samples (about 4.5 std), at a sixth of the cost.
SESSION = "b"
SAMPLES = 100_000
NOISE_DEG = 0.05
RUNS = 16


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(samples_dir() / "puma_true.yaml")


@pytest.fixture(scope="module")
def clean(geometry: Geometry) -> SimulatedLog:
    truth = load_truth(samples_dir() / "puma_truth.yaml")
    return simulate(geometry, truth, SimulationOptions(samples=SAMPLES, noise_deg=0.0),
                    session=SESSION)


def _joint_log(sim: SimulatedLog, position: np.ndarray, name: str = "mc") -> JointLog:
    return JointLog(stamps_ns=sim.stamps_ns, joint_names=sim.joint_names, position=position,
                    velocity=None, effort=None, source=LogSource(path=name, format="csv"))


def _uncorrected(contact: ContactEstimate) -> tuple[np.ndarray, np.ndarray]:
    """Position and std before the correction (both are in the result)."""
    assert contact.position is not None and contact.bias is not None
    assert contact.bias_std is not None
    return contact.position + contact.bias, np.sqrt(contact.std**2 - contact.bias_std**2)


def test_monte_carlo_z_scores_are_centred_after_the_correction(geometry, clean) -> None:
    truth = np.asarray(clean.environment.point)
    rng = np.random.default_rng(2024)
    z_raw = np.empty((RUNS, 3))
    z = np.empty((RUNS, 3))
    for k in range(RUNS):
        noise = rng.normal(size=clean.clean_position.shape) * math.radians(NOISE_DEG)
        contact = estimate_joint_log(_joint_log(clean, clean.clean_position + noise),
                                     geometry).contacts[0]
        assert contact.bias_corrected and contact.joint_noise is not None
        # the joint noise comes back from the residuals (4096 pairs: ~1 % precision), and the
        # residuals are white: nothing flags a misfit
        assert math.degrees(contact.joint_noise) == pytest.approx(NOISE_DEG, rel=0.05)
        assert contact.joint_noise_prismatic is None  # no prismatic joint moves link 3
        assert "not trusted" not in contact.bias_note
        raw_position, raw_std = _uncorrected(contact)
        z_raw[k] = (raw_position - truth) / raw_std
        z[k] = (contact.position - truth) / contact.std
    # 3 standard errors of the mean of RUNS z-scores (their spread is ~1 by construction)
    tolerance = 3.0 / math.sqrt(RUNS)
    # without the correction the error is several std on the in-plane axes ...
    assert np.max(np.abs(z_raw.mean(axis=0))) > 3.0, z_raw.mean(axis=0)
    # ... with it every axis is centred within the Monte Carlo noise, and the std stays honest
    assert np.all(np.abs(z.mean(axis=0)) < tolerance), z.mean(axis=0)
    # Two-sided: here the bias is ~4.5 std, so the std it reports is dominated by what it keeps
    # of the bias (`BIAS_UNCERTAINTY`, 10 %: z spread ~0.9 on the biased axes).  The spread of
    # RUNS z-scores is known to ~18 %: below 0.45 the std is too large (10 times the bias
    # uncertainty gives ~0.2), above 1.5 too small.
    spread = z.std(axis=0, ddof=1)
    assert np.all((spread > 0.45) & (spread < 1.5)), spread


@pytest.mark.slow
@pytest.mark.parametrize(("noise_deg", "samples", "runs", "flagged"), [
    (0.02, 200_000, 8, True),  # the review's case: 22 % of the scatter white
    (0.05, 100_000, 16, False),  # more joint noise: 65 % white, the correction stands
])
def test_ruler_geometry_misfit_is_not_counted_as_joint_noise(
    geometry: Geometry, noise_deg: float, samples: int, runs: int, flagged: bool
) -> None:
    """The ruler geometry leaves a 0.75 mm rms misfit, smooth in sample order.  Read as joint
    noise it gave 0.042 deg for 0.02 and a 4.4 times too large "correction"; the correction must
    not claim more than the true errors-in-variables bias of the ruler estimate (the Monte Carlo
    mean error against the noise-free ruler estimate), and the note must flag the misfit when
    it is most of the scatter."""
    ruler = load_geometry(samples_dir() / "puma_ruler.yaml")
    truth = load_truth(samples_dir() / "puma_truth.yaml")
    clean = simulate(geometry, truth, SimulationOptions(samples=samples, noise_deg=0.0), session="d")
    plain = EstimateOptions(correct_bias=False)
    reference = estimate_joint_log(_joint_log(clean, clean.clean_position), ruler, plain)
    assert reference.contacts[0].position is not None
    rng = np.random.default_rng(31)
    error, claimed = np.empty((runs, 3)), np.empty((runs, 3))
    for k in range(runs):
        noise = rng.normal(size=clean.clean_position.shape) * math.radians(noise_deg)
        contact = estimate_joint_log(_joint_log(clean, clean.clean_position + noise),
                                     ruler).contacts[0]
        assert contact.bias is not None and contact.position is not None
        assert contact.joint_noise is not None
        assert math.degrees(contact.joint_noise) == pytest.approx(noise_deg, rel=0.05)
        error[k] = contact.position + contact.bias - reference.contacts[0].position
        claimed[k] = contact.bias
        assert ("does not fit" in contact.bias_note) == flagged, contact.bias_note
        assert ("not trusted" in contact.bias_note) == flagged
        if flagged:  # the whole bias estimate stays in the std
            assert contact.bias_std is not None
            np.testing.assert_allclose(contact.bias_std, np.abs(contact.bias), rtol=0.05)
    true_bias = error.mean(axis=0)
    standard_error = error.std(axis=0, ddof=1) / math.sqrt(runs)
    # it is a bias: the Monte Carlo resolves it (else the comparison below would say nothing)
    assert np.linalg.norm(true_bias) > 5 * np.linalg.norm(standard_error)
    # not claimed larger than it is, axis by axis within 3 standard errors ...
    mean_claim = claimed.mean(axis=0)
    assert np.all(np.abs(mean_claim) < np.abs(true_bias) + 3 * standard_error), (
        mean_claim, true_bias, standard_error)
    # ... and in the right direction, at least half of it (the formula is second order at a
    # geometry that does not fit)
    assert mean_claim @ true_bias > 0.5 * true_bias @ true_bias


def test_no_noise_no_correction(geometry, clean) -> None:
    joint_log = _joint_log(clean, clean.clean_position)
    corrected = estimate_joint_log(joint_log, geometry).contacts[0]
    plain = estimate_joint_log(joint_log, geometry, EstimateOptions(correct_bias=False)).contacts[0]
    assert corrected.bias_corrected and not plain.bias_corrected
    assert plain.bias is None and plain.bias_note
    assert corrected.joint_noise is not None and math.degrees(corrected.joint_noise) < 1e-5
    assert corrected.bias is not None and np.all(np.abs(corrected.bias) < 1e-12)
    assert corrected.position is not None and plain.position is not None
    np.testing.assert_allclose(corrected.position, plain.position, rtol=0, atol=1e-12)
    np.testing.assert_allclose(corrected.std, plain.std, rtol=1e-6)
    assert corrected.bias_note == ""  # nothing worth a note


def test_reservoir_depends_on_the_sample_index_only() -> None:
    rows = np.arange(50_000, dtype=np.float64)[:, None] * np.array([[1.0, -1.0]])
    chunked = []
    for sizes in ([50_000], [1, 4095, 7, 40_000, 5897], [997] * 51, [1] * 3 + [49_997]):
        reservoir = SampleReservoir()
        start = 0
        for size in sizes:
            reservoir.add(start, rows[start:start + size])
            start += size
        assert start >= len(rows) and len(reservoir) == RESERVOIR_SIZE
        chunked.append(reservoir.pairs())
    for previous, current in chunked[1:]:
        np.testing.assert_array_equal(current, chunked[0][1])
        np.testing.assert_array_equal(previous, chunked[0][0])
    previous, current = chunked[0]
    kept = current[:, 0]
    assert np.all(np.diff(kept) > 0)  # sample order
    # every kept sample comes with the one just before it, across chunk boundaries too
    np.testing.assert_array_equal(previous, current - rows[1])
    # a thinned subset spread over the whole log, not its first samples
    assert kept.min() < 2_000 and kept.max() > 48_000
    assert abs(np.median(kept) - 25_000) < 2_500


def test_a_short_log_keeps_every_sample_with_a_predecessor() -> None:
    reservoir = SampleReservoir()
    reservoir.add(0, np.arange(300.0)[:, None])
    previous, current = reservoir.pairs()
    np.testing.assert_array_equal(current[:, 0], np.arange(1.0, 300.0))
    np.testing.assert_array_equal(previous[:, 0], np.arange(299.0))
    # after a gap in the sample indices the first new sample has no predecessor: not kept
    reservoir.add(400, np.arange(400.0, 410.0)[:, None])
    previous, current = reservoir.pairs()
    assert 400.0 not in current[:, 0] and 401.0 in current[:, 0]
    np.testing.assert_array_equal(previous[:, 0], current[:, 0] - 1.0)


def test_streamed_equals_batch_with_the_correction(geometry, clean, tmp_path: Path) -> None:
    # 30k samples: several times the reservoir, so chunking could change the subset if it mattered
    short = SimulatedLog(**{**vars(clean), "stamps_ns": clean.stamps_ns[:30_000],
                            "clean_position": clean.clean_position[:30_000]})
    rng = np.random.default_rng(5)
    noisy = short.clean_position + rng.normal(size=short.clean_position.shape) * math.radians(0.02)
    path = tmp_path / "sweep.csv"
    write_log(path, short.stamps_ns, short.joint_names, noisy, format="csv")
    batch = estimate_joint_log(load_window(path, EstimateOptions()), geometry).contacts[0]
    streamed = estimate_log(path, geometry, chunk_messages=7_777).contacts[0]
    assert batch.bias is not None and streamed.bias is not None
    assert streamed.bias_corrected and batch.bias_corrected
    assert streamed.position is not None and batch.position is not None
    np.testing.assert_allclose(streamed.position, batch.position, rtol=0, atol=1e-9)
    # the reservoir is the same subset, so the bias agrees to rounding
    np.testing.assert_allclose(streamed.bias, batch.bias, rtol=1e-9, atol=0)
    # the sandwich meat cancels to the residual size; on a third of a sweep it keeps ~6 digits
    np.testing.assert_allclose(streamed.std, batch.std, rtol=1e-5)


def test_poses_without_joint_values_say_the_bias_was_not_estimated(geometry, clean) -> None:
    spec = geometry.contacts[0]
    robot = geometry.require_robot()
    q = robot.configurations(_joint_log(clean, clean.clean_position), geometry.joint_names)[:5_000]
    accumulator = LinearAccumulator(spec)
    accumulator.update(*robot.frame_poses(spec.link, q))  # what --follow does
    estimate = accumulator.estimate()
    assert estimate.bias is None and not estimate.bias_corrected
    assert estimate.bias_note == NO_JOINT_VALUES
    assert estimate.to_json()["bias"] is None and estimate.to_json()["bias_corrected"] is False


def test_report_names_a_large_bias(geometry, clean) -> None:
    rng = np.random.default_rng(9)
    noisy = clean.clean_position + rng.normal(size=clean.clean_position.shape) * math.radians(0.05)
    result = estimate_joint_log(_joint_log(clean, noisy, "big.csv"), geometry)
    contact = result.contacts[0]
    _, raw_std = _uncorrected(contact)
    assert contact.bias is not None and np.max(np.abs(contact.bias) / raw_std) > 2.0
    text = format_estimates([result])
    bias_line = next(line for line in text.splitlines() if line.strip().startswith("bias"))
    # the line names the joint noise the correction used
    words = re.search(r"joint noise ([0-9.]+) deg biased the position by .*; corrected$", bias_line)
    assert words is not None, bias_line
    assert float(words.group(1)) == pytest.approx(0.05, rel=0.05)
    document = contact.to_json()
    assert document["bias_corrected"] is True
    assert document["bias"] == pytest.approx(list(contact.bias))
    assert document["joint_noise_deg"] == pytest.approx(0.05, rel=0.05)
    assert document["bias_note"] == contact.bias_note
