"""Weights on a stride after the first epoch (`lcest.linear.WEIGHT_STRIDE`): ``W_i`` evaluated at
every 16th sample of each later epoch and held for the samples up to the next one.  Seeded Monte
Carlo against the exact weights (stride 1) on the same noise draws, with `WEIGHT_EPOCH` made small
so that a 2000-sample session spans eight epochs (seven of them strided): the spread, the bound and
the std's honesty; and the feeding invariants (any chunking, Jacobians of the needed rows only)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import lcest.linear
from lcest.demo import samples_dir
from lcest.estimate import EstimateOptions, estimate_joint_log, feed_accumulator
from lcest.geometry import Geometry, load_geometry
from lcest.linear import LinearAccumulator
from tests.test_weighted import _joint_log, _session

RUNS = 40
SAMPLES = 2000
EPOCH = 250
NOISE_DEG = 0.02


@pytest.fixture(scope="module")
def geometry() -> Geometry:
    return load_geometry(samples_dir() / "puma_true.yaml")


def test_strided_weights_keep_the_spread_the_bound_and_an_honest_std(
    geometry: Geometry, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(lcest.linear, "WEIGHT_EPOCH", EPOCH)
    sim = _session(geometry, "c", SAMPLES)
    truth = np.asarray(sim.environment.point)
    rng = np.random.default_rng(2121)
    found: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {1: [], 16: []}
    for _ in range(RUNS):
        q = sim.clean_position + rng.normal(size=sim.clean_position.shape) * math.radians(NOISE_DEG)
        for stride, rows in found.items():  # the same draw through both
            monkeypatch.setattr(lcest.linear, "WEIGHT_STRIDE", stride)
            contact = estimate_joint_log(_joint_log(sim, q), geometry,
                                         EstimateOptions(correct_bias=False)).contacts[0]
            assert contact.position is not None and contact.crlb_std is not None
            rows.append((contact.position - truth, contact.std, contact.crlb_std))
    exact_errors = np.array([e for e, _, _ in found[1]])
    strided_errors = np.array([e for e, _, _ in found[16]])
    exact_spread = exact_errors.std(axis=0, ddof=1)
    strided_spread = strided_errors.std(axis=0, ddof=1)
    exact_bound = np.mean([b for _, _, b in found[1]], axis=0)
    strided_bound = np.mean([b for _, _, b in found[16]], axis=0)
    strided_std = np.mean([s for _, s, _ in found[16]], axis=0)
    # paired draws: the two spreads differ only by what the held weights change
    assert np.all(np.abs(strided_spread / exact_spread - 1.0) < 0.03), strided_spread / exact_spread
    # the bound built from the held weights is within 1 % of the exact one
    assert np.all(np.abs(strided_bound / exact_bound - 1.0) < 0.01), strided_bound / exact_bound
    # the reported std still describes the strided estimate's spread, neither too large nor too
    # small: within 3 of the spread's own relative std 1 / sqrt(2 (RUNS - 1))
    tolerance = 3.0 / math.sqrt(2.0 * (RUNS - 1))
    assert np.all(np.abs(strided_std / strided_spread - 1.0) < tolerance), strided_std / strided_spread
    assert np.all(np.abs(strided_spread / strided_bound - 1.0) < tolerance), strided_spread / strided_bound


def test_first_epoch_is_weighted_exactly(geometry: Geometry, monkeypatch: pytest.MonkeyPatch) -> None:
    """A log within the first epoch (every log of up to 65536 samples) does not see the stride."""
    sim = _session(geometry, "b", 600)
    q = sim.clean_position + np.random.default_rng(3).normal(size=sim.clean_position.shape) * 1e-3
    results = []
    for stride in (1, 16):
        monkeypatch.setattr(lcest.linear, "WEIGHT_STRIDE", stride)
        results.append(estimate_joint_log(_joint_log(sim, q), geometry).contacts[0])
    assert results[0].position is not None and results[1].position is not None
    np.testing.assert_array_equal(results[0].position, results[1].position)
    np.testing.assert_array_equal(results[0].std, results[1].std)


@pytest.mark.parametrize("chunk", [37, 250, 1000])
def test_strided_sums_do_not_depend_on_the_chunks_or_on_extra_jacobians(
    geometry: Geometry, monkeypatch: pytest.MonkeyPatch, chunk: int
) -> None:
    """Chunks that start inside a stride carry the held weight; Jacobians of every sample give
    the same sums as those of the rows `jacobian_rows` names."""
    monkeypatch.setattr(lcest.linear, "WEIGHT_EPOCH", EPOCH)
    sim = _session(geometry, "c", 1500)
    q_log = sim.clean_position + np.random.default_rng(5).normal(size=sim.clean_position.shape) * 3e-4
    contact = geometry.contacts[0]
    q = geometry.configurations(_joint_log(sim, q_log), contact.name)
    whole = LinearAccumulator(contact)
    feed_accumulator(whole, q, geometry, contact, with_configurations=False, chunk=len(q))
    chunked = LinearAccumulator(contact)
    feed_accumulator(chunked, q, geometry, contact, with_configurations=False, chunk=chunk)
    robot = geometry.require_robot()
    columns = robot.moving_columns(contact.link)
    kinds = tuple(robot.joint_kinds[c] for c in columns)
    full = LinearAccumulator(contact)  # every sample's Jacobian handed over
    for start in range(0, len(q), chunk):
        rot, trans, jac = robot.frame_jacobians(contact.link, q[start:start + chunk], columns)
        full.update(rot, trans, jacobians=jac, joint_kinds=kinds)
    a, b, c = (acc.estimate() for acc in (whole, chunked, full))
    assert a.position is not None and b.position is not None and c.position is not None
    assert a.crlb_std is not None and b.crlb_std is not None
    scale = np.abs(a.position).max()
    np.testing.assert_allclose(b.position, a.position, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(b.crlb_std, a.crlb_std, rtol=1e-10)
    np.testing.assert_array_equal(c.position, b.position)
    # the stride is in force: the strided sums differ from the exact ones
    monkeypatch.setattr(lcest.linear, "WEIGHT_STRIDE", 1)
    exact = LinearAccumulator(contact)
    feed_accumulator(exact, q, geometry, contact, with_configurations=False, chunk=chunk)
    exact_estimate = exact.estimate()
    assert exact_estimate.position is not None
    assert np.abs(exact_estimate.position - b.position).max() > 1e-14 * scale
