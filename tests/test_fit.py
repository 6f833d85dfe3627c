"""lcest.fit, the misfit gate: the residual test against the joint-noise model, its hooks in
estimate (JSON, text, report, exit 3, --allow-misfit) and calibrate's per-log check (a slipped
log named and left out).  Seeded, small versions of bench/bench_misfit.py."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from lcest.calib.calibrate import CalibrationOptions
from lcest.calib.run import calibrate_logs
from lcest.formats.writers import write_log

from lcest import units
from lcest.demo import samples_dir
from lcest.eiv import RESERVOIR_SIZE
from lcest.estimate import EstimateOptions, estimate_joint_log, estimate_log, quality_failures
from lcest.fit import ALPHA, TEST_NAME, find_jump, series_check, whiteness_check
from lcest.geometry import Geometry, load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.simulate import SimulatedLog, SimulationOptions, load_truth, simulate, truth_from_dict

SAMPLES = samples_dir()
GOOD_LOGS = ("puma_ref.csv", "puma_b.bag", "puma_c_ros2")


def _white(rng: np.random.Generator, n: int, components: int = 2) -> np.ndarray:
    """Independent zero-mean residuals whose std grows tenfold along the series."""
    scale = np.geomspace(1e-4, 1e-3, n)[:, None]
    return rng.normal(size=(n, components)) * scale


def _smooth(n: int, rms: float) -> np.ndarray:
    """A residual part smooth in time: two slow waves of rms ``rms`` per sample."""
    phase = np.linspace(0.0, 3.0 * np.pi, n)
    return rms * np.column_stack([np.sin(phase), np.cos(phase)])


# --- the test itself, on arrays ---------------------------------------------------------------


def test_heteroscedastic_white_residuals_pass_at_the_nominal_rate() -> None:
    """z is standard normal under independent noise however its variance changes: at a 5 %
    level about 5 % of 400 series fail (binomial 3 sigma: 2-8 %), at the gate's level none."""
    rng = np.random.default_rng(3)
    z, consistent = [], []
    for _ in range(400):
        series = _white(rng, 1200)
        check = whiteness_check(series[1:], series[:-1])
        assert check is not None and check.test == TEST_NAME and check.pairs == 1199
        z.append(check.statistic)
        consistent.append(check.consistent)
    z_values = np.array(z)
    rate = float(np.mean(z_values > 1.6448536269514722))
    assert 0.02 <= rate <= 0.08, rate
    assert abs(z_values.mean()) < 3 / math.sqrt(400)
    assert 0.85 < z_values.std() < 1.15
    assert sum(not c for c in consistent) <= 2  # expected 0.4 at ALPHA = 1e-3


def test_a_smooth_part_fails_and_its_size_is_measured() -> None:
    rng = np.random.default_rng(4)
    noise = _white(rng, 1200)
    for rms in (3e-4, 1e-3):
        series = noise + _smooth(1200, rms)
        check = whiteness_check(series[1:], series[:-1])
        assert check is not None and not check.consistent
        assert check.p_value < ALPHA and check.statistic > 0
        # the smooth part's rms per sample (per component pair), within the noise's scatter
        assert check.smooth_rms == pytest.approx(rms, rel=0.15)
        assert "the geometry does not fit this log" in check.verdict()
        assert f"{units.mm(check.smooth_rms, digits=2, significant=True)} smooth part" in check.verdict()
    # a tiny smooth part, below the noise's resolution at this length, passes
    series = noise + _smooth(1200, 1e-5)
    check = whiteness_check(series[1:], series[:-1])
    assert check is not None and check.consistent


def test_too_few_pairs_is_no_test_and_no_scatter_is_consistent() -> None:
    assert whiteness_check(np.zeros((5, 2)), np.zeros((5, 2))) is None
    check = whiteness_check(np.zeros((100, 2)), np.zeros((100, 2)))
    assert check is not None and check.consistent and check.smooth_rms == 0.0


def test_series_check_uses_the_reservoir_pairs_of_a_long_series() -> None:
    rng = np.random.default_rng(5)
    series = _white(rng, 3 * RESERVOIR_SIZE)
    check = series_check(series)
    assert check is not None and check.pairs == RESERVOIR_SIZE and check.consistent
    failed = series_check(series + _smooth(len(series), 5e-4))
    assert failed is not None and not failed.consistent


def test_a_step_is_found_where_it_is_and_a_smooth_misfit_has_none() -> None:
    rng = np.random.default_rng(6)
    noise = _white(rng, 1200)
    times = np.arange(1200) * 0.01
    step = noise.copy()
    step[700:] += np.array([0.004, -0.003])
    jump = find_jump(step, times)
    assert jump is not None
    assert abs(jump.sample - 700) <= 2 and jump.time_s == pytest.approx(7.0, abs=0.03)
    assert jump.size == pytest.approx(0.005, rel=0.1)
    assert f"jump by {jump.size * 1e3:.3g} mm at 7 s: a slip?" in jump.words()
    checked = series_check(step, times)
    assert checked is not None and checked.jump is not None and "a slip?" in checked.verdict()
    # the same misfit spread smoothly over the log: no jump
    assert find_jump(noise + _smooth(1200, 2e-3)) is None
    assert find_jump(noise) is None


# --- estimate ---------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def true_geometry() -> Geometry:
    return load_geometry(SAMPLES / "puma_true.yaml")


@pytest.fixture(scope="module")
def clean_b(true_geometry: Geometry) -> SimulatedLog:
    truth = load_truth(SAMPLES / "puma_truth.yaml")
    return simulate(true_geometry, truth, SimulationOptions(samples=1200, noise_deg=0.0),
                    session="b")


def _joint_log(sim: SimulatedLog, position: np.ndarray) -> JointLog:
    return JointLog(stamps_ns=sim.stamps_ns, joint_names=sim.joint_names, position=position,
                    velocity=None, effort=None, source=LogSource(path="mc", format="csv"))


def _tilted(geometry: Geometry, at_contact: float) -> Geometry:
    """The forearm edge tilted towards link y (the joint 2/3 axis, a direction the planar
    sweep observes) so that it is ``at_contact`` metres off at the contact, 0.355 m along it."""
    spec = geometry.contacts[0]
    direction = np.array([0.0, at_contact / 0.355, 1.0])
    shape = replace(spec.shape, direction=direction / np.linalg.norm(direction))
    return replace(geometry, contacts=(replace(spec, shape=shape),))


def test_true_geometry_passes_and_5_mm_off_fails(true_geometry, clean_b) -> None:
    """Both directions on the same seeded noise: 30 runs each (bench_misfit: 0 of 200 false
    alarms and 100 % detection at 5 mm for this error)."""
    wrong = _tilted(true_geometry, 0.005)
    rng = np.random.default_rng(8)
    for _ in range(30):
        noisy = clean_b.clean_position + rng.normal(size=clean_b.clean_position.shape) * math.radians(0.02)
        good = estimate_joint_log(_joint_log(clean_b, noisy), true_geometry).contacts[0]
        bad = estimate_joint_log(_joint_log(clean_b, noisy), wrong).contacts[0]
        assert good.fit is not None and good.fit.consistent, good.fit
        assert bad.fit is not None and not bad.fit.consistent, bad.fit
        assert good.fit.pairs == bad.fit.pairs == 1199


def test_whole_log_and_robust_paths_test_too(true_geometry, clean_b) -> None:
    """The whole-log solvers (robust loss, kept residuals) run the same test on every pair."""
    rng = np.random.default_rng(9)
    noisy = clean_b.clean_position + rng.normal(size=clean_b.clean_position.shape) * math.radians(0.02)
    joint_log = _joint_log(clean_b, noisy)
    streamed = estimate_joint_log(joint_log, true_geometry).contacts[0]
    for options in (EstimateOptions(loss="huber"), EstimateOptions(keep_residuals=True)):
        good = estimate_joint_log(joint_log, true_geometry, options).contacts[0]
        bad = estimate_joint_log(joint_log, _tilted(true_geometry, 0.005), options).contacts[0]
        assert good.fit is not None and good.fit.consistent
        assert bad.fit is not None and not bad.fit.consistent
    kept = estimate_joint_log(joint_log, true_geometry, EstimateOptions(keep_residuals=True))
    assert kept.contacts[0].fit is not None and streamed.fit is not None
    # same pairs, same point up to the bias correction: nearly the same statistic
    assert kept.contacts[0].fit.statistic == pytest.approx(streamed.fit.statistic, abs=0.05)


def test_streamed_log_gives_the_chunking_independent_answer(tmp_path, true_geometry) -> None:
    whole = estimate_log(SAMPLES / "puma_d.csv", true_geometry).contacts[0]
    chunked = estimate_log(SAMPLES / "puma_d.csv", true_geometry, chunk_messages=97).contacts[0]
    assert whole.fit is not None and chunked.fit is not None
    assert chunked.fit.statistic == pytest.approx(whole.fit.statistic, rel=1e-6, abs=1e-9)
    assert chunked.fit.pairs == whole.fit.pairs == 1199


PROBE_GEOMETRY = """\
lcest: 1
robot: puma560
contacts:
  - name: probe
    link: link6
    shape: {type: point, point: [0.0, 0.0, 0.1]}
    environment: plane
  - name: ball
    link: link6
    shape: {type: sphere, center: [0.0, 0.0, 0.1], radius: 0.03}
    environment: plane
"""
PROBE_SESSION = {
    "motion": {"start": {"joint2": math.pi / 4, "joint3": math.pi, "joint5": math.pi / 4},
               "sweep": {"joint1": [-0.3, 0.3], "joint5": [-0.2, 0.2]},
               "solve": ["joint2", "joint3"], "cycles": 2},
    "environment": {"touch": {"normal": [0, 0, 1]}},
}


@pytest.mark.parametrize("contact", ["probe", "ball"])
def test_plane_contacts_pass_with_the_true_geometry_and_fail_5_mm_off(tmp_path, contact) -> None:
    (tmp_path / "geo.yaml").write_text(PROBE_GEOMETRY)
    geometry = load_geometry(tmp_path / "geo.yaml")
    truth = truth_from_dict({"lcest": 1, "sessions": [{**PROBE_SESSION, "contact": contact}]})
    sim = simulate(geometry, truth, SimulationOptions(samples=1200, noise_deg=0.02, seed=2))
    spec = geometry.contact(contact)
    # along the tool axis: the sweep tilts it, so the height it adds changes along the sweep
    # (noise-free, it leaves a 0.57 mm residual; along the tool x and y the plane absorbs it)
    off = np.array([0.0, 0.0, 0.005])
    shape = (replace(spec.shape, point=np.asarray(spec.shape.point) + off) if contact == "probe"
             else replace(spec.shape, center=np.asarray(spec.shape.center) + off))
    wrong = replace(geometry, contacts=(replace(spec, shape=shape),))
    options = EstimateOptions(contact=contact)
    good = estimate_joint_log(_joint_log(sim, sim.position), geometry, options).contacts[0]
    bad = estimate_joint_log(_joint_log(sim, sim.position), wrong, options).contacts[0]
    assert good.fit is not None and good.fit.consistent, good.fit
    assert bad.fit is not None and not bad.fit.consistent, bad.fit


def test_quality_gate_names_the_misfit_unless_allowed(true_geometry) -> None:
    ruler = load_geometry(SAMPLES / "puma_ruler.yaml")
    result = estimate_log(SAMPLES / "puma_d.csv", ruler)
    reasons = quality_failures([result])
    assert len(reasons) == 1 and "the geometry does not fit this log" in reasons[0]
    assert "run lcest calibrate" in reasons[0]
    assert quality_failures([result], allow_misfit=True) == []
    assert quality_failures([estimate_log(SAMPLES / "puma_d.csv", true_geometry)]) == []


def test_cli_ruler_geometry_exits_3_with_the_verdict(run_cli, tmp_path) -> None:
    logs = [SAMPLES / name for name in ("puma_b.bag", "puma_d.csv", "puma_e.mcap")]
    ruler = run_cli("estimate", *logs, "--geometry", SAMPLES / "puma_ruler.yaml")
    assert ruler.exit_code == 3, ruler
    assert ruler.stdout.count("fit           the geometry does not fit this log") == 3
    assert "quality gate failed" in ruler.stderr and "smooth part" in ruler.stderr
    reported = run_cli("estimate", logs[1], "--geometry", SAMPLES / "puma_ruler.yaml",
                       "--report", tmp_path / "report")
    assert reported.exit_code == 3, reported
    report = (tmp_path / "report" / "report.md").read_text()
    assert "Does the geometry fit?" in report and "the geometry does not fit this log" in report
    assert "the geometry does not fit this log" in (tmp_path / "report" / "report.html").read_text()

    allowed = run_cli("estimate", *logs, "--geometry", SAMPLES / "puma_ruler.yaml",
                      "--allow-misfit", "--json")
    assert allowed.exit_code == 0, allowed
    document = json.loads(allowed.stdout)
    assert document["quality_gate"]["passed"]
    for result in document["results"]:
        fit = result["contacts"][0]["fit"]
        assert set(fit) == {"consistent", "test", "statistic", "p_value", "smooth_rms", "pairs",
                            "alpha", "rms", "jump", "verdict"}
        assert fit["alpha"] == ALPHA and fit["jump"] is None and fit["rms"] is None
        assert fit["consistent"] is False and fit["test"] == TEST_NAME
        assert fit["p_value"] < ALPHA and 2e-4 < fit["smooth_rms"] < 5e-3

    true = run_cli("estimate", *logs, "--geometry", SAMPLES / "puma_true.yaml", "--json")
    assert true.exit_code == 0, true
    for result in json.loads(true.stdout)["results"]:
        assert result["contacts"][0]["fit"]["consistent"] is True


# --- calibrate --------------------------------------------------------------------------------


def _slip_log(path: Path, geometry: Geometry) -> Path:
    """Session d of the samples whose arm-rest point moves 6 mm (world z) halfway (at 6 s):
    the first half of one simulated log, the second half of another with the moved point."""
    truth = load_truth(SAMPLES / "puma_truth.yaml")
    session = truth.session("d")
    assert session.environment is not None and session.environment.point is not None
    moved = replace(session.environment,
                    point=np.asarray(session.environment.point) + np.array([0.0, 0.0, 0.006]))
    slipped = replace(truth, sessions=(replace(session, environment=moved),))
    options = SimulationOptions(samples=1200, noise_deg=0.02, seed=7)
    before = simulate(geometry, truth, options, session="d")
    after = simulate(geometry, slipped, replace(options, seed=8), session="d")
    position = np.vstack([before.position[:600], after.position[600:]])
    return write_log(path, before.stamps_ns, before.joint_names, position, format="csv")


def _calibrate(logs, tmp_path):  # type: ignore[no-untyped-def]
    return calibrate_logs(logs, SAMPLES / "puma_ruler.yaml", reference=SAMPLES / "puma_reference.yaml",
                          options=CalibrationOptions(leave_one_out=False))


def test_calibrate_leaves_a_slipped_log_out_and_names_it(tmp_path, true_geometry) -> None:
    good = [SAMPLES / name for name in GOOD_LOGS]
    slip = _slip_log(tmp_path / "session3.csv", true_geometry)
    clean = _calibrate(good, tmp_path)
    assert clean.excluded == ()
    assert all(item.fit is not None and item.fit.consistent for item in clean.logs)
    result = _calibrate([*good, slip], tmp_path)
    assert [Path(item.log).name for item in result.excluded] == ["session3.csv"]
    (excluded,) = result.excluded
    assert excluded.fit is not None and excluded.fit.jump is not None
    assert excluded.fit.jump.time_s == pytest.approx(6.0, abs=0.05)
    assert "a slip?" in excluded.fit.verdict()
    assert {Path(item.log).name for item in result.logs} == set(GOOD_LOGS)
    # the geometry is the one calibrated without the slipped log
    np.testing.assert_allclose(result.contacts[0].shape.point, clean.contacts[0].shape.point,
                               atol=1e-9)
    # without the check the slip pulls the edge by about a millimetre
    pulled = calibrate_logs([*good, slip], SAMPLES / "puma_ruler.yaml",
                            reference=SAMPLES / "puma_reference.yaml",
                            options=CalibrationOptions(leave_one_out=False, check_fit=False))
    assert np.linalg.norm(pulled.contacts[0].shape.point - clean.contacts[0].shape.point) > 5e-4


def test_cli_calibrate_says_which_log_was_left_out_and_fails_on_a_majority(run_cli, tmp_path,
                                                                           true_geometry) -> None:
    slip = _slip_log(tmp_path / "session3.csv", true_geometry)
    good = [SAMPLES / name for name in GOOD_LOGS]
    out = run_cli("calibrate", *good, slip, "--geometry", SAMPLES / "puma_ruler.yaml",
                  "--reference", SAMPLES / "puma_reference.yaml", "-o", tmp_path / "c.yaml",
                  "--no-leave-one-out", "--json")
    assert out.exit_code == 0, out
    document = json.loads(out.stdout)
    assert [Path(e["log"]).name for e in document["excluded"]] == ["session3.csv"]
    assert "a slip?" in document["excluded"][0]["fit"]["verdict"]
    assert all(e["fit"]["consistent"] for e in document["logs"])
    # one good log and the slipped one: the slip is not a minority, it stays and fails the gate
    pair = run_cli("calibrate", good[1], slip, "--geometry", SAMPLES / "puma_ruler.yaml",
                   "-o", tmp_path / "d.yaml", "--no-leave-one-out")
    assert pair.exit_code == 3, pair
    assert "session3.csv" in pair.stderr and "a slip?" in pair.stderr
    assert "session3.csv: forearm_edge: the residuals jump" in pair.stdout
    allowed = run_cli("calibrate", good[1], slip, "--geometry", SAMPLES / "puma_ruler.yaml",
                      "-o", tmp_path / "e.yaml", "--no-leave-one-out", "--allow-misfit")
    assert allowed.exit_code == 0, allowed
    assert "a slip?" in allowed.stdout


def test_stated_joint_noise_tests_the_residuals_size_both_ways(true_geometry, clean_b) -> None:
    """--joint-noise: the true 0.02 deg passes (z of the size test about standard normal over
    runs), half of it fails with the rms verdict, and the whiteness verdict still leads for a
    misfitting geometry."""
    rng = np.random.default_rng(10)
    z = []
    for _ in range(20):
        noisy = clean_b.clean_position + rng.normal(size=clean_b.clean_position.shape) * math.radians(0.02)
        joint_log = _joint_log(clean_b, noisy)
        stated = estimate_joint_log(joint_log, true_geometry,
                                    EstimateOptions(joint_noise=0.02)).contacts[0].fit
        assert stated is not None and stated.consistent and stated.rms is not None
        assert stated.rms.expected_rms == pytest.approx(stated.rms.rms, rel=0.1)
        z.append(stated.rms.statistic)
        low = estimate_joint_log(joint_log, true_geometry,
                                 EstimateOptions(joint_noise=0.01)).contacts[0].fit
        assert low is not None and not low.consistent and low.rms is not None
        assert not low.rms.consistent
        assert "times the rms the stated joint noise makes" in low.verdict()
        assert low.rms.rms / low.rms.expected_rms == pytest.approx(2.0, rel=0.1)
    assert abs(float(np.mean(z))) < 3 / math.sqrt(20) + 0.2 and 0.5 < float(np.std(z)) < 1.6
    # the huber path states it too; with a wrong geometry the smooth part is what is said
    wrong = estimate_joint_log(joint_log, _tilted(true_geometry, 0.005),
                               EstimateOptions(joint_noise=0.02, loss="huber")).contacts[0].fit
    assert wrong is not None and not wrong.consistent and wrong.rms is not None
    assert "smooth part" in wrong.verdict() and "rms against the stated joint noise" in wrong.test


def test_normal_tail_equals_scipys_ndtr() -> None:
    """`normal_sf` (stdlib erfc, to spare importing scipy.special) is scipy's ``ndtr(-z)``."""
    from scipy.special import ndtr

    from lcest.fit import normal_sf

    for z in np.concatenate([np.linspace(-37.0, 37.0, 2001), [0.0, 1.959963984540054]]):
        expected = float(ndtr(-z))
        assert normal_sf(float(z)) == pytest.approx(expected, rel=1e-12, abs=0.0), z
    assert normal_sf(1.959963984540054) == pytest.approx(0.025, rel=1e-15)


def test_a_stated_noise_of_zero_fails_the_size_test_with_a_verdict_not_a_crash() -> None:
    """Library callers may state zero joint noise: any residual is then too large, and the
    verdict says so in words (it divided by the expected rms of zero before)."""
    from lcest.fit import JointNoiseStd, rms_check

    rng = np.random.default_rng(5)
    series = _white(rng, 600)
    white = whiteness_check(series[1:], series[:-1])
    assert white is not None and white.consistent
    check = rms_check(white, series, np.ones((600, 2)), JointNoiseStd(0.0, 0.0))
    assert check.rms is not None and check.rms.expected_rms == 0.0
    assert not check.consistent
    assert "larger than the rms the stated joint noise makes" in check.verdict()
    noisy = rms_check(white, series, np.ones((600, 2)), JointNoiseStd(1e-6, 1e-6))
    assert "times the rms" in noisy.verdict()
