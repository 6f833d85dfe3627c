"""The geometry's own uncertainty in the std (lcest.geometry_std): seeded Monte Carlo against the
truth in both directions, the prior and the calibrated covariance, streamed against batch, the
report, the quality gate, and the covariance block of a geometry file.

The Monte Carlo hands the estimate a geometry file whose shape is the true one moved by an error
drawn from the stated uncertainty (and fresh joint noise), as bench/bench_geometry_std.py does with
200 runs per case; here 60 runs, so the spread of the errors is known to about 1 / sqrt(2 * 59)
= 9 %: the reported std must match it within 30 % either way.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
from lcest.calib.params import shape_model
from lcest.formats.writers import write_log

from lcest.demo import samples_dir
from lcest.errors import GeometryError
from lcest.estimate import EstimateOptions, estimate_joint_log, estimate_log, load_window
from lcest.geometry import Geometry, load_geometry
from lcest.geometry_std import (
    GEOMETRY_CALIBRATED,
    GEOMETRY_EXACT,
    GEOMETRY_PRIOR,
    covariance_document,
    geometry_uncertainty,
)
from lcest.jointlog import JointLog, LogSource
from lcest.results import ContactEstimate
from lcest.simulate import SimulatedLog, SimulationOptions, simulate, truth_from_dict

RUNS = 60
NOISE_DEG = 0.02
#: the reported std over the Monte Carlo spread: 3.3 standard errors of a 60-run spread
RATIO_LOW, RATIO_HIGH = 0.7, 1.3

#: The true sample edge (sample_logs/puma_true.yaml), as exact, and with the ruler file's prior.
EDGE = (samples_dir() / "puma_true.yaml").read_text()
EDGE_PRIOR = EDGE + "    prior: {point: 0.03, direction_deg: 5}\n"


def _edge_session() -> dict:
    """Sample session d (sample_logs/puma_truth.yaml) with joint 1 solving too, so that a
    tilted edge keeps the contact."""
    import yaml

    truth = yaml.safe_load((samples_dir() / "puma_truth.yaml").read_text())
    session = next(s for s in truth["sessions"] if s["name"] == "d")
    session["motion"]["solve"] = ["joint1", "joint3"]
    session.pop("logs")
    return session


EDGE_SESSION = _edge_session()
PLANE = """\
lcest: 1
robot: puma560
contacts:
  - name: probe
    link: link3
    shape: {type: point, point: [0.0, 0.0, 0.12]}
    environment: plane
    prior: {point: 0.01}
"""
SPHERE = """\
lcest: 1
robot: puma560
contacts:
  - name: ball
    link: link3
    shape: {type: sphere, center: [0.0, 0.0, 0.1], radius: 0.04}
    environment: point
    prior: {point: 0.003, radius: 0.002}
"""
CHI2_95_3 = 7.814727903251178  # chi-square quantiles, 95 %, 3 and 4 degrees of freedom
CHI2_95_4 = 9.487729036781154


def _geometry(tmp_path: Path, name: str, text: str) -> Geometry:
    path = tmp_path / name
    path.write_text(text)
    return load_geometry(path)


def _with_covariance(names: list[str], covariance: np.ndarray) -> str:
    """The edge geometry with a ``covariance:`` block as calibrate writes it."""
    import yaml

    block = yaml.safe_dump({"covariance": covariance_document(names, covariance)})
    return EDGE + "".join(f"    {line}\n" for line in block.splitlines())


def _joint_log(sim: SimulatedLog, position: np.ndarray) -> JointLog:
    return JointLog(stamps_ns=sim.stamps_ns, joint_names=sim.joint_names, position=position,
                    velocity=None, effort=None, source=LogSource(path="mc", format="csv"))


def _simulated(geometry: Geometry, session: dict, samples: int = 600,
               noise_deg: float = 0.0) -> SimulatedLog:
    truth = truth_from_dict({"lcest": 1, "sessions": [session]})
    return simulate(geometry, truth, SimulationOptions(samples=samples, noise_deg=noise_deg))


def _plane_error(estimate: ContactEstimate, points: np.ndarray, true_normal: np.ndarray,
                 true_offset: float) -> np.ndarray:
    """Estimate minus truth in the plane's reported parameters (tilt_1, tilt_2, offset): the
    chart's axes come from the swept ``points`` (world, with the file's shape) as lcest.linear
    builds them."""
    from lcest.shapes import canonical_sign

    centroid = points.mean(axis=0)
    axis_1 = canonical_sign(np.linalg.eigh(np.cov((points - centroid).T))[1][:, 2])
    assert estimate.plane is not None
    normal = estimate.plane[0]
    axis_2 = np.cross(normal, axis_1)
    if true_normal @ normal < 0:
        true_normal, true_offset = -true_normal, -true_offset
    scaled = true_normal / float(true_normal @ normal)
    truth = np.array([scaled @ axis_1, scaled @ axis_2,
                      true_offset / float(true_normal @ normal) - float(scaled @ centroid)])
    return -truth


def _monte_carlo(geometry: Geometry, sim: SimulatedLog, seed: int) -> tuple[np.ndarray, np.ndarray,
                                                                            np.ndarray, float]:
    """Errors, reported std (total), noise-only std per run, and the 95 % ellipsoid coverage."""
    spec = geometry.contacts[0]
    uncertainty = geometry_uncertainty(spec)
    assert uncertainty is not None
    values, vectors = np.linalg.eigh(uncertainty.covariance)
    root = vectors * np.sqrt(np.clip(values, 0.0, None))
    rng = np.random.default_rng(seed)
    errors, stds, noise, inside = [], [], [], []
    for _ in range(RUNS):
        moved = shape_model(spec).shape_at(root @ rng.normal(size=len(values)))
        off = dataclasses.replace(geometry, contacts=(dataclasses.replace(spec, shape=moved),))
        q_log = sim.clean_position + rng.normal(size=sim.clean_position.shape) * math.radians(
            NOISE_DEG)
        estimate = estimate_joint_log(_joint_log(sim, q_log), off).contacts[0]
        assert estimate.identifiable, estimate.identifiability
        assert estimate.position is not None
        error = estimate.position - np.asarray(sim.environment.point)
        errors.append(error)
        stds.append(estimate.std)
        noise.append(estimate.std_noise)
        inside.append(float(error @ np.linalg.solve(estimate.covariance, error)) <= CHI2_95_3)
    return np.array(errors), np.array(stds), np.array(noise), float(np.mean(inside))


def _check_honest(errors: np.ndarray, stds: np.ndarray, noise: np.ndarray, coverage: float) -> None:
    spread = errors.std(axis=0, ddof=1)
    ratio = stds.mean(axis=0) / spread
    # two-sided: a std too large fails as well as one too small
    assert np.all((ratio > RATIO_LOW) & (ratio < RATIO_HIGH)), ratio
    # 60 runs resolve the coverage to ~3 %: 95 % expected
    assert 0.85 <= coverage <= 1.0, coverage
    # the joint noise alone would claim a far smaller std: the geometry term is what is checked
    assert np.all(noise.mean(axis=0) / spread < 0.2), noise.mean(axis=0) / spread


def test_edge_prior_std_matches_the_monte_carlo_spread(tmp_path: Path) -> None:
    geometry = _geometry(tmp_path, "edge.yaml", EDGE_PRIOR)
    sim = _simulated(geometry, EDGE_SESSION)
    _check_honest(*_monte_carlo(geometry, sim, seed=5))


def _sweep(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A smooth sweep, as a robot makes one: phase (n,) of a Lissajous path and link orientations
    (n, 3, 3) turning with it by up to ~0.3 rad from a base pose, from a random start phase.

    Smooth matters: a geometry error then leaves a smooth misfit in the residuals, which the
    sandwich (a per-sample noise model) does not take for noise.  Poses drawn independently per
    sample would turn the misfit into white noise, counted by the noise part as well.
    """
    from scipy.spatial.transform import Rotation

    phase = np.linspace(0.0, 6.0 * np.pi, n) + rng.uniform(0.0, 2.0 * np.pi)
    turns = np.column_stack([0.25 * np.sin(0.7 * phase + 1.0), 0.25 * np.cos(1.1 * phase),
                             0.2 * np.sin(0.5 * phase)])
    return phase, (Rotation.from_rotvec(turns) * Rotation.from_rotvec([0.2, -0.1, 0.4])).as_matrix()


def _check_spread(errors: np.ndarray, stds: np.ndarray, inside: list[bool]) -> None:
    spread = errors.std(axis=0, ddof=1)
    ratio = stds.mean(axis=0) / spread
    assert np.all((ratio > RATIO_LOW) & (ratio < RATIO_HIGH)), ratio
    assert 0.85 <= float(np.mean(inside)) <= 1.0, np.mean(inside)


def test_plane_prior_std_matches_the_monte_carlo_spread(tmp_path: Path) -> None:
    """A probe 12 cm out of a turning link swept over a plane; the probe's true position is the
    file's moved by an error drawn from the prior, per run, so the swept points (and the plane
    the file's probe gives) change with it.  The error is measured in the estimate's own chart."""
    from lcest.solve import solve_contact

    geometry = _geometry(tmp_path, "plane.yaml", PLANE)
    spec = geometry.contacts[0]
    rng = np.random.default_rng(6)
    n, normal, offset = 2000, np.array([0.0, 0.0, 1.0]), 0.2
    errors, stds, inside = [], [], []
    for _ in range(RUNS):
        phase, rotations = _sweep(rng, n)
        true_probe = np.asarray(spec.shape.point) + 0.01 * rng.normal(size=3)  # type: ignore[attr-defined]
        on_plane = np.column_stack([0.05 * np.sin(phase), 0.03 * np.sin(1.5 * phase + 0.3),
                                    np.full(n, offset)])
        translations = on_plane - rotations @ true_probe + 2e-4 * rng.normal(size=(n, 3))
        estimate = solve_contact(spec, rotations, translations, sigma=2e-4)
        assert estimate.identifiable, estimate.identifiability
        swept = rotations @ np.asarray(spec.shape.point) + translations  # type: ignore[attr-defined]
        error = _plane_error(estimate, swept, normal, offset)
        errors.append(error)
        stds.append(estimate.std)
        inside.append(float(error @ np.linalg.solve(estimate.covariance, error)) <= CHI2_95_3)
    _check_spread(np.array(errors), np.array(stds), inside)


def test_nonlinear_pairs_carry_the_geometry_term(tmp_path: Path) -> None:
    """A sphere (a nonlinear pair, trust-region path) rolling on a point: its true centre and
    radius are the file's moved by errors drawn from the prior; the std (geometry term by the
    implicit-function derivative) matches the Monte Carlo spread."""
    from lcest.solve import solve_contact

    geometry = _geometry(tmp_path, "sphere.yaml", SPHERE)
    spec = geometry.contacts[0]
    rng = np.random.default_rng(9)
    n, contact = 300, np.array([0.5, 0.1, 0.3])
    errors, stds, inside = [], [], []
    for _ in range(RUNS):
        phase, rotations = _sweep(rng, n)
        centre = np.asarray(spec.shape.center) + 0.003 * rng.normal(size=3)  # type: ignore[attr-defined]
        radius = spec.shape.radius + 0.002 * rng.normal()  # type: ignore[attr-defined]
        # the contact point seen from the link lies on the true sphere, on a cap around
        # (0, 0, -1) of the link that the sweep rolls over
        cap = np.column_stack([0.4 * np.sin(0.9 * phase), 0.4 * np.cos(1.3 * phase), -np.ones(n)])
        local = centre + radius * cap / np.linalg.norm(cap, axis=1)[:, None]
        translations = contact - np.einsum("nij,nj->ni", rotations, local)
        translations += 1e-4 * rng.normal(size=translations.shape)
        estimate = solve_contact(spec, rotations, translations, sigma=1e-4)
        assert estimate.identifiable and estimate.converged, estimate.identifiability
        assert estimate.geometry_uncertainty == GEOMETRY_PRIOR
        assert estimate.position is not None
        error = estimate.position - contact
        errors.append(error)
        stds.append(estimate.std)
        inside.append(float(error @ np.linalg.solve(estimate.covariance, error)) <= CHI2_95_3)
    _check_spread(np.array(errors), np.array(stds), inside)


def test_a_calibrated_covariance_with_correlations_is_used_whole(tmp_path: Path) -> None:
    """A covariance whose point and tilt errors are strongly correlated (as calibrate's are): the
    full matrix gives the right spread; its diagonal alone does not."""
    names = ["point.x", "point.y", "direction.x", "direction.y"]
    std = np.array([0.002, 0.001, 0.006, 0.003])
    correlation = np.eye(4)
    correlation[0, 2] = correlation[2, 0] = -0.95
    covariance = correlation * np.outer(std, std)
    geometry = _geometry(tmp_path, "calibrated.yaml", _with_covariance(names, covariance))
    uncertainty = geometry_uncertainty(geometry.contacts[0])
    assert uncertainty is not None and uncertainty.source == GEOMETRY_CALIBRATED
    np.testing.assert_allclose(uncertainty.covariance, covariance)
    sim = _simulated(geometry, EDGE_SESSION)
    errors, stds, _, coverage = _monte_carlo(geometry, sim, seed=7)
    spread = errors.std(axis=0, ddof=1)
    ratio = stds.mean(axis=0) / spread
    assert np.all((ratio > RATIO_LOW) & (ratio < RATIO_HIGH)), ratio
    assert 0.85 <= coverage <= 1.0, coverage
    # without the correlations the std would be off by far more than the Monte Carlo's reach
    diagonal = _geometry(tmp_path, "diagonal.yaml", _with_covariance(names, np.diag(std**2)))
    uncorrelated = estimate_joint_log(_joint_log(sim, sim.clean_position), diagonal).contacts[0]
    off = uncorrelated.std / spread
    assert np.any((off < RATIO_LOW) | (off > RATIO_HIGH)), off


def test_the_calibrated_file_carries_the_full_covariance_and_estimate_reads_it(
    tmp_path: Path, run_cli,
) -> None:
    samples = samples_dir()
    out = tmp_path / "calibrated.yaml"
    result = run_cli("calibrate", samples / "puma_ref.csv", samples / "puma_d.csv",
                     samples / "puma_e.mcap", "--geometry", samples / "puma_ruler.yaml",
                     "--reference", samples / "puma_reference.yaml", "-o", out)
    assert result.exit_code == 0, result
    geometry = load_geometry(out)
    spec = geometry.contacts[0]
    block = spec.metadata["covariance"]
    assert block["parameters"] == ["point.x", "point.y", "direction.x", "direction.y"]
    matrix = np.array(block["matrix"])
    # the per-parameter std calibrate writes are the square roots of its diagonal
    assert math.sqrt(matrix[0, 0]) == pytest.approx(spec.metadata["std"]["point"]["x"], rel=1e-9)
    tilt = math.degrees(math.atan(math.sqrt(matrix[2, 2])))
    assert tilt == pytest.approx(spec.metadata["std"]["direction_deg"]["x"], rel=1e-9)
    # with correlations: point.x and the tilt towards x trade against each other
    assert abs(matrix[0, 2]) / math.sqrt(matrix[0, 0] * matrix[2, 2]) > 0.3
    estimate = estimate_log(samples / "puma_d.csv", geometry).contacts[0]
    assert estimate.geometry_uncertainty == GEOMETRY_CALIBRATED
    truth = np.array([0.640178161082, 0.492943801052, 0.6989885017])
    assert estimate.position is not None
    # the calibrated point is within 3 std of the truth on every axis, and the std is not the
    # joint noise's alone
    assert np.all(np.abs(estimate.position - truth) < 3 * estimate.std)
    assert np.all(estimate.std_geometry > 3 * estimate.std_noise)


def test_streamed_batch_and_chunked_estimates_agree_on_the_geometry_term(tmp_path: Path) -> None:
    geometry = _geometry(tmp_path, "edge.yaml", EDGE_PRIOR)
    sim = _simulated(geometry, EDGE_SESSION, samples=3000, noise_deg=NOISE_DEG)
    path = tmp_path / "sweep.csv"
    write_log(path, sim.stamps_ns, sim.joint_names, sim.position, format="csv")
    batch = estimate_joint_log(load_window(path, EstimateOptions()), geometry).contacts[0]
    streamed = estimate_log(path, geometry, chunk_messages=777).contacts[0]
    assert batch.covariance_geometry is not None and streamed.covariance_geometry is not None
    np.testing.assert_allclose(streamed.covariance_geometry, batch.covariance_geometry, rtol=1e-6)
    np.testing.assert_allclose(streamed.std, batch.std, rtol=1e-6)
    # the robust loss (re-weighted closed forms) and the nonlinear path keep the term too
    robust = estimate_joint_log(load_window(path, EstimateOptions()), geometry,
                                EstimateOptions(loss="huber")).contacts[0]
    assert robust.covariance_geometry is not None
    np.testing.assert_allclose(robust.std, batch.std, rtol=0.2)


def test_std_splits_into_noise_and_geometry_and_the_verdict_is_unchanged(tmp_path: Path) -> None:
    exact = _geometry(tmp_path, "exact.yaml", EDGE)
    prior = _geometry(tmp_path, "prior.yaml", EDGE_PRIOR)
    sim = _simulated(exact, EDGE_SESSION, noise_deg=NOISE_DEG)
    a = estimate_joint_log(_joint_log(sim, sim.position), exact).contacts[0]
    b = estimate_joint_log(_joint_log(sim, sim.position), prior).contacts[0]
    assert a.geometry_uncertainty == GEOMETRY_EXACT and b.geometry_uncertainty == GEOMETRY_PRIOR
    assert a.covariance_geometry is None and np.all(a.std_geometry == 0.0)
    np.testing.assert_allclose(a.std_noise, a.std)
    np.testing.assert_allclose(b.std**2, b.std_noise**2 + b.std_geometry**2, rtol=1e-9)
    np.testing.assert_allclose(b.std_noise, a.std, rtol=1e-9)  # same log, same noise part
    assert (a.identifiable, a.identifiability, a.condition) == (
        b.identifiable, b.identifiability, b.condition)
    assert b.geometry_parameters == ("point.x", "point.y", "direction.x", "direction.y")
    out = b.to_json()
    assert out["geometry_uncertainty"] == "prior" and len(out["std_geometry"]) == 3
    assert out["std"] == pytest.approx(list(b.std))
    assert a.to_json()["geometry_uncertainty"] == "exact"


def test_the_ruler_case_no_longer_passes_a_tight_require_std(tmp_path: Path, run_cli) -> None:
    """Ruler geometry 2-3 cm off with its 3 cm prior: the point is 37-39 mm off; the std says so
    and --require-std 5 mm fails the gate (exit 3, report written); the exact true geometry
    passes the same gate."""
    samples = samples_dir()
    report = tmp_path / "ruler.json"
    # --allow-misfit: the std alone fails the gate (the misfit test would too, lcest.fit)
    ruler = run_cli("estimate", samples / "puma_ref.csv", "--geometry", samples / "puma_ruler.yaml",
                    "--require-std", "0.005", "--allow-misfit", "-o", report)
    assert ruler.exit_code == 3, ruler
    assert "exceeds --require-std" in ruler.stderr and "does not fit" not in ruler.stderr
    loose = run_cli("estimate", samples / "puma_ref.csv", "--geometry", samples / "puma_ruler.yaml",
                    "--require-std", "0.1", "--allow-misfit")
    assert loose.exit_code == 0, loose  # the geometry term is 27-42 mm, not more
    assert "std geometry" in ruler.stdout and "from the geometry file's prior" in ruler.stdout
    import json

    contact = json.loads(report.read_text())["results"][0]["contacts"][0]
    assert contact["geometry_uncertainty"] == "prior" and max(contact["std"]) > 0.02
    assert max(contact["std_noise"]) < 0.001
    true = run_cli("estimate", samples / "puma_ref.csv", "--geometry", samples / "puma_true.yaml",
                   "--require-std", "0.005")
    assert true.exit_code == 0, true
    assert "geometry      taken as exact" in true.stdout


@pytest.mark.parametrize(("block", "problem"), [
    ("{parameters: [point.x], matrix: [[1.0e-6, 0.0]]}", "expected 1 rows of 1 numbers"),
    ("{parameters: [point.z], matrix: [[1.0e-6]]}", "'point.z' is not a parameter of this edge"),
    ("{parameters: [point.x, point.y], matrix: [[1.0e-6, 2.0e-6], [2.0e-6, 1.0e-6]]}",
     "not positive semi-definite"),
    ("{parameters: [point.x, point.y], matrix: [[1.0e-6, 1.0e-7], [0.0, 1.0e-6]]}",
     "not symmetric"),
    ("{parameters: [point.x], matrix: [[.inf]]}", "must be finite"),
    ("[1, 2]", "expected {parameters: [names], matrix: [[numbers]]}"),
])
def test_a_bad_covariance_block_is_refused_naming_the_key(tmp_path: Path, block: str,
                                                          problem: str, run_cli) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text(EDGE + f"    covariance: {block}\n")
    with pytest.raises(GeometryError) as info:
        load_geometry(path)
    assert "contacts[0].covariance" in str(info.value) and problem in str(info.value)
    result = run_cli("estimate", samples_dir() / "puma_ref.csv", "--geometry", path)
    assert result.exit_code == 1 and result.stdout == ""
    assert result.stderr.count("\n") == 1 and result.stderr.startswith("lcest: error: ")


def test_followed_updates_carry_the_geometry_term_as_the_batch_estimate(tmp_path: Path) -> None:
    """`lcest estimate --follow` solves from the same running sums: every update, with its bias
    recomputed or carried over, has the batch estimate's geometry term and total std."""
    import io

    from lcest.follow import FollowOptions, FollowUpdate, follow

    geometry = _geometry(tmp_path, "edge.yaml", EDGE_PRIOR)
    sim = _simulated(geometry, EDGE_SESSION, samples=2100, noise_deg=0.05)
    path = tmp_path / "sweep.csv"
    write_log(path, sim.stamps_ns, sim.joint_names, sim.position, format="csv")
    updates: list[FollowUpdate] = []
    follow("-", geometry, FollowOptions(contact="forearm_edge", every_n=700), updates.append,
           stdin=io.BytesIO(path.read_bytes()))
    assert [u.samples for u in updates][:3] == [700, 1400, 2100]  # and the final update
    assert any(u.bias_carried for u in updates)  # the carried path is covered too
    for update in updates:
        head = JointLog(stamps_ns=sim.stamps_ns[:update.samples], joint_names=sim.joint_names,
                        position=sim.position[:update.samples], velocity=None, effort=None,
                        source=LogSource(path="head", format="csv"))
        batch = estimate_joint_log(head, geometry).contacts[0]
        online = update.contacts[0].estimate
        assert online.geometry_uncertainty == GEOMETRY_PRIOR
        assert online.covariance_geometry is not None and batch.covariance_geometry is not None
        np.testing.assert_allclose(online.covariance_geometry, batch.covariance_geometry,
                                   rtol=1e-6)
        np.testing.assert_allclose(online.std, batch.std, rtol=0.02)
        np.testing.assert_allclose(online.std**2, online.std_noise**2 + online.std_geometry**2,
                                   rtol=1e-9)


def _line_error(estimate: ContactEstimate, line_point: np.ndarray,
                line_direction: np.ndarray) -> np.ndarray:
    """Estimate minus truth in the line's reported parameters (tilt_1, tilt_2, shift_1,
    shift_2), in the estimate's own chart (axes and pivot as its message prints them)."""
    from lcest.shapes import perpendicular_basis

    assert estimate.line is not None
    pivot, direction = estimate.line
    axis_1 = perpendicular_basis(direction, canonical=True)[0]
    axis_2 = np.cross(direction, axis_1)
    true = line_direction * (1.0 if line_direction @ direction > 0 else -1.0)
    scaled = true / float(true @ direction)
    tilts = np.array([scaled @ axis_1, scaled @ axis_2])
    # the true line's point where it crosses the plane through the pivot across the estimate
    crossing = line_point + scaled * float(direction @ (pivot - line_point))
    shifts = np.array([axis_1 @ (crossing - pivot), axis_2 @ (crossing - pivot)])
    return -np.concatenate([tilts, shifts])


@pytest.mark.slow
def test_edge_against_line_carries_the_geometry_term(tmp_path: Path) -> None:
    """An edge sliding along a world line (trust-region path): its true point and direction are
    the file's moved by errors drawn from the prior; the std matches the Monte Carlo spread."""
    from lcest.solve import solve_contact

    text = EDGE.replace("environment: point", "environment: line") + (
        "    prior: {point: 0.003, direction_deg: 1}\n")
    geometry = _geometry(tmp_path, "edge_line.yaml", text)
    spec = geometry.contacts[0]
    model = shape_model(spec)
    rng = np.random.default_rng(12)
    n = 400  # fewer samples: the misfit counted in the noise part too shows (README)
    line_direction = np.array([1.0, 0.3, 0.1]) / np.linalg.norm([1.0, 0.3, 0.1])
    line_point = np.array([0.3, 0.2, 0.5])
    prior_std = np.array([0.003, 0.003, math.tan(math.radians(1)), math.tan(math.radians(1))])
    errors, stds, inside = [], [], []
    for _ in range(RUNS):
        phase, rotations = _sweep(rng, n)
        true_edge = model.shape_at(prior_std * rng.normal(size=4))
        edge_direction = np.einsum("nij,j->ni", rotations, true_edge.direction)  # type: ignore[attr-defined]
        contact = line_point + np.outer(0.15 * np.sin(0.8 * phase), line_direction)
        along = 0.08 * np.cos(1.7 * phase)
        translations = (contact - np.einsum("nij,j->ni", rotations, true_edge.point)  # type: ignore[attr-defined]
                        - along[:, None] * edge_direction + 1e-4 * rng.normal(size=(n, 3)))
        estimate = solve_contact(spec, rotations, translations, sigma=1e-4)
        assert estimate.identifiable and estimate.converged, estimate.identifiability
        error = _line_error(estimate, line_point, line_direction)
        errors.append(error)
        stds.append(estimate.std)
        inside.append(float(error @ np.linalg.solve(estimate.covariance, error)) <= CHI2_95_4)
    _check_spread(np.array(errors), np.array(stds), inside)


def test_calibrated_joint_offsets_join_the_geometry_term(tmp_path: Path) -> None:
    """A covariance over the edge and the offsets of joints 2 and 3, correlated as calibrate's
    are: each run's file is off by the drawn shape error and its log by the drawn offset errors;
    the std matches the spread.  The robust loss (no joint values in its closed forms) says the
    offsets are left out."""
    names = ["point.x", "point.y", "direction.x", "direction.y", "joint_offset.joint2",
             "joint_offset.joint3"]
    std = np.array([0.002, 0.001, 0.004, 0.002, 0.002, 0.003])
    correlation = np.eye(6)
    correlation[0, 4] = correlation[4, 0] = 0.6
    correlation[2, 5] = correlation[5, 2] = -0.7
    covariance = correlation * np.outer(std, std)
    geometry = _geometry(tmp_path, "offsets.yaml", _with_covariance(names, covariance))
    spec = geometry.contacts[0]
    sim = _simulated(geometry, EDGE_SESSION)
    columns = [sim.joint_names.index("joint2"), sim.joint_names.index("joint3")]
    values, vectors = np.linalg.eigh(covariance)
    root = vectors * np.sqrt(values)
    rng = np.random.default_rng(21)
    errors, stds, inside = [], [], []
    for _ in range(RUNS):
        draw = root @ rng.normal(size=6)
        moved = shape_model(spec).shape_at(draw[:4])
        off = dataclasses.replace(geometry, contacts=(dataclasses.replace(spec, shape=moved),))
        q_log = sim.clean_position + rng.normal(size=sim.clean_position.shape) * math.radians(
            NOISE_DEG)
        q_log[:, columns] += draw[4:]
        estimate = estimate_joint_log(_joint_log(sim, q_log), off).contacts[0]
        assert estimate.geometry_parameters == tuple(names) and not estimate.geometry_note
        assert estimate.position is not None
        error = estimate.position - np.asarray(sim.environment.point)
        errors.append(error)
        stds.append(estimate.std)
        inside.append(float(error @ np.linalg.solve(estimate.covariance, error)) <= CHI2_95_3)
    _check_spread(np.array(errors), np.array(stds), inside)
    robust = estimate_joint_log(_joint_log(sim, sim.clean_position), geometry,
                                EstimateOptions(loss="huber")).contacts[0]
    assert "joint offsets (joint2, joint3) is not propagated" in robust.geometry_note
    assert robust.geometry_parameters == tuple(names[:4])
