"""End-to-end estimate on the PUMA 560: accuracy, honest uncertainty, identifiability.

Truth comes from seeded simulations (`lcest.simulate`), tolerances from the noise.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import chi2

from lcest.demo import samples_dir
from lcest.estimate import EstimateOptions, estimate_joint_log, estimate_log, estimate_many
from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulationOptions, load_truth, simulate

NOISE_DEG = 0.02
SAMPLES = 1200


@pytest.fixture(scope="module")
def puma():
    folder = samples_dir()
    return (
        load_geometry(folder / "puma_true.yaml"),
        load_geometry(folder / "puma_ruler.yaml"),
        load_truth(folder / "puma_truth.yaml"),
    )


def _joint_log(stamps, names, position) -> JointLog:
    return JointLog(stamps_ns=stamps, joint_names=names, position=position, velocity=None,
                    effort=None, source=LogSource("synthetic", "csv"))


@pytest.mark.slow
def test_monte_carlo_uncertainty_is_honest(puma):
    """200 seeded runs at 0.02 deg: 95 % ellipsoid covers 90-99 %, std within 15 % of spread."""
    true_geometry, _, truth = puma
    sim = simulate(true_geometry, truth, SimulationOptions(samples=SAMPLES, noise_deg=0.0),
                   session="b")
    p_true = np.asarray(sim.environment.point)
    rng = np.random.default_rng(20071)
    runs = 200
    errors, stds, inside = [], [], 0
    for _ in range(runs):
        noisy = sim.clean_position + rng.normal(size=sim.clean_position.shape) * np.deg2rad(NOISE_DEG)
        contact = estimate_joint_log(_joint_log(sim.stamps_ns, sim.joint_names, noisy),
                                     true_geometry).contacts[0]
        assert contact.identifiable
        error = contact.position - p_true
        errors.append(error)
        stds.append(contact.std)
        inside += error @ np.linalg.solve(contact.covariance, error) <= chi2.ppf(0.95, 3)
    spread = np.std(errors, axis=0, ddof=1)
    reported = np.mean(stds, axis=0)
    coverage = inside / runs
    assert 0.90 <= coverage <= 0.99, coverage
    np.testing.assert_array_less(np.abs(reported / spread - 1.0), 0.15)


def test_true_geometry_recovers_contact_well_under_a_millimetre(puma):
    true_geometry, _, truth = puma
    for seed, session in enumerate(truth.sessions[:3], start=11):
        sim = simulate(true_geometry, truth,
                       SimulationOptions(samples=SAMPLES, noise_deg=NOISE_DEG, seed=seed),
                       session=session.name)
        contact = estimate_joint_log(_joint_log(sim.stamps_ns, sim.joint_names, sim.position),
                                     true_geometry).contacts[0]
        error = contact.position - np.asarray(sim.environment.point)
        assert np.linalg.norm(error) < 0.5e-3
        # and consistent with its own covariance (chi-square, 3 dof, 99.9 %)
        assert error @ np.linalg.solve(contact.covariance, error) < chi2.ppf(0.999, 3)
        # the link point lies on the true edge
        np.testing.assert_allclose(contact.link_point[:2], [0.06, -0.045], atol=1e-3)


def test_ruler_geometry_is_off_by_centimetres(puma):
    _, ruler, truth = puma
    folder = samples_dir()
    for session in truth.sessions:
        result = estimate_log(folder / session.logs[0], ruler)
        error = np.linalg.norm(result.contacts[0].position - np.asarray(session.environment.point))
        assert 0.02 < error < 0.08, (session.name, error)


def test_robot_at_rest_is_not_identifiable(puma):
    true_geometry, _, truth = puma
    sim = simulate(true_geometry, truth, SimulationOptions(samples=SAMPLES, noise_deg=0.0),
                   session="ref")
    rng = np.random.default_rng(3)
    still = np.repeat(sim.clean_position[:1], SAMPLES, axis=0)
    still = still + rng.normal(size=still.shape) * np.deg2rad(NOISE_DEG)
    contact = estimate_joint_log(_joint_log(sim.stamps_ns, sim.joint_names, still),
                                 true_geometry).contacts[0]
    assert not contact.identifiable
    assert "not identifiable" in contact.identifiability
    assert not np.isfinite(contact.weak_std)
    assert not np.all(np.isfinite(contact.std))  # no confident number for the weak direction


def test_link2_contact_cannot_be_estimated(tmp_path):
    """PUMA link 2 (the paper's example): joints 1-2 cannot slide it over a point."""
    geometry_file = tmp_path / "link2.yaml"
    geometry_file.write_text(
        "lcest: 1\nrobot: puma560\ncontacts:\n  - name: upper_arm\n    link: link2\n"
        "    shape: {type: edge, point: [-0.2, 0.0, 0.05], direction: [1, 0, 0]}\n"
        "    environment: point\n"
    )
    geometry = load_geometry(geometry_file)
    rng = np.random.default_rng(5)
    n = 800
    names = tuple(f"joint{i}" for i in range(1, 7))
    position = np.zeros((n, 6))
    position[:, :2] = [0.1, 0.4]  # joints 1-2 hold the contact: link 2 cannot move
    position[:, 2:] = np.linspace(-0.5, 0.5, n)[:, None]  # distal joints sweep
    position += rng.normal(size=position.shape) * np.deg2rad(NOISE_DEG)
    stamps = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 10_000_000
    contact = estimate_joint_log(_joint_log(stamps, names, position), geometry).contacts[0]
    assert not contact.identifiable
    assert "link2" in contact.identifiability or "turned" in contact.identifiability


def test_window_restricts_samples(puma):
    true_geometry, _, _ = puma
    folder = samples_dir()
    full = estimate_log(folder / "puma_ref.csv", true_geometry)
    part = estimate_log(folder / "puma_ref.csv", true_geometry,
                        EstimateOptions(start_s=2.0, end_s=6.0))
    assert part.samples_used == 401  # 100 Hz, both ends inclusive
    assert full.samples_used == SAMPLES
    # a window is a subset: its estimate agrees within the combined uncertainty
    diff = part.contacts[0].position - full.contacts[0].position
    assert np.all(np.abs(diff) < 4 * part.contacts[0].std)


def test_many_logs_in_parallel_equal_serial_and_keep_order(puma, tmp_path):
    true_geometry, _, _ = puma
    folder = samples_dir()
    bad = tmp_path / "bad.csv"
    bad.write_text("time,joint1\n0.0,1.0\n0.1\n")
    logs = [str(folder / "puma_b.bag"), str(bad), str(folder / "puma_ref.csv")]
    serial = list(estimate_many(logs, true_geometry, jobs=1))
    parallel = list(estimate_many(logs, true_geometry, jobs=2))
    assert [r.log for r in parallel] == logs
    assert serial[1].error is not None and parallel[1].error is not None
    for a, b in zip(serial, parallel):
        assert a.to_json() == b.to_json()


def test_streamed_closed_form_equals_batch_solve(puma):
    """The streaming path (poses in chunks into running sums) equals one batch solve."""
    from lcest.estimate import EstimateOptions, feed_accumulator, finish_accumulator, link_poses
    from lcest.linear import LinearAccumulator
    from lcest.solve import solve_contact

    true_geometry, _, _ = puma
    from lcest.formats import read_log

    joint_log = read_log(samples_dir() / "puma_d.csv")
    contact = true_geometry.contacts[0]
    batch = solve_contact(contact, *link_poses(joint_log, true_geometry, contact))
    q = true_geometry.require_robot().configurations(joint_log, true_geometry.joint_names)
    # the unweighted closed form, as solve_contact solves it (the weighted one is not)
    accumulator = LinearAccumulator(contact, weighted=False)
    feed_accumulator(accumulator, q, true_geometry, contact, with_configurations=False, chunk=97)
    streamed = finish_accumulator(accumulator, true_geometry, contact, None,
                                  EstimateOptions(correct_bias=False))
    np.testing.assert_allclose(streamed.position, batch.position, rtol=0, atol=1e-12)
    # the meat is rebuilt from moment sums: a little cancellation, far below any std that matters
    np.testing.assert_allclose(streamed.covariance, batch.covariance, rtol=1e-6, atol=1e-20)
    assert streamed.identifiable == batch.identifiable


def test_geometry_and_results_pickle_for_cluster_engines(puma):
    """`estimate_log` can be mapped with Dask/Ray/multiprocessing: its arguments pickle."""
    import pickle

    true_geometry, _, _ = puma
    copy = pickle.loads(pickle.dumps(true_geometry))
    assert copy == true_geometry
    here = estimate_log(samples_dir() / "puma_d.csv", true_geometry)
    there = pickle.loads(pickle.dumps(estimate_log(samples_dir() / "puma_d.csv", copy)))
    assert there.to_json() == here.to_json()


def test_at_rest_no_axis_the_weak_direction_reaches_gets_a_confident_std(puma):
    """The weak direction of an at-rest log is mostly x but leans into z: z is undetermined too."""
    true_geometry, _, truth = puma
    sim = simulate(true_geometry, truth, SimulationOptions(samples=SAMPLES, noise_deg=0.0),
                   session="ref")
    rng = np.random.default_rng(11)
    still = np.repeat(sim.clean_position[:1], SAMPLES, axis=0)
    still = still + rng.normal(size=still.shape) * np.deg2rad(NOISE_DEG)
    # The solver's own verdict, without estimate's at-rest check of the joint ranges.
    from lcest.estimate import link_poses
    from lcest.solve import solve_contact

    joint_log = _joint_log(sim.stamps_ns, sim.joint_names, still)
    spec = true_geometry.contacts[0]
    contact = solve_contact(spec, *link_poses(joint_log, true_geometry, spec))
    reach = np.abs(contact.weak_direction)
    assert not contact.identifiable
    for axis in range(3):
        if reach[axis] > 0.01:
            assert not np.isfinite(contact.std[axis]), (axis, reach)
