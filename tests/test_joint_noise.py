"""Joint noise per kind (lcest.eiv.joint_noise_fit) and its use in estimate on a Cartesian stage.

Revolute (rad) and prismatic (m) joints carry one noise variance each; fitting one for both read
0.0016 deg on a stage with 0.02 deg and 0.02 mm.  Seeded synthetic truth; tolerances from the
fit's own sandwich covariance or the sampling spread of 4096 reservoir pairs.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from lcest.eiv import joint_noise_fit
from lcest.estimate import estimate_joint_log
from lcest.geometry import load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.jointnoise import JointNoise, bias_step, second_difference
from lcest.simulate import SimulationOptions, simulate, truth_from_dict

REVOLUTE = math.radians(0.02)  # rad
PRISMATIC = 0.02e-3  # m


def _scatter(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample scatter of a 1-component residual driven by both kinds, and the sensitivities
    (lever arms 2-15 cm for the revolute joints, direction cosines for the prismatic ones)."""
    sensitivity = np.column_stack([rng.uniform(0.02, 0.15, n) ** 2 * 2, rng.uniform(0.3, 1.0, n)])
    residual = (
        rng.normal(size=n) * REVOLUTE * np.sqrt(sensitivity[:, 0])
        + rng.normal(size=n) * PRISMATIC * np.sqrt(sensitivity[:, 1])
    )
    return residual**2, sensitivity


def test_two_kinds_recovered_within_their_reported_std() -> None:
    rng = np.random.default_rng(3)
    z = []
    for _ in range(100):
        scatter, sensitivity = _scatter(rng, 4096)
        noise = joint_noise_fit(scatter, sensitivity)
        assert noise.revolute is not None and noise.prismatic is not None
        std = np.sqrt(np.diag(noise.covariance))
        z.append((noise.variances - [REVOLUTE**2, PRISMATIC**2]) / std)
    z_scores = np.array(z)
    # each kind unbiased (mean of 100 unit z-scores: sd 0.1) and its reported std honest
    assert np.all(np.abs(z_scores.mean(axis=0)) < 0.4), z_scores.mean(axis=0)
    assert np.all(np.abs(z_scores.std(axis=0, ddof=1) - 1.0) < 0.25), z_scores.std(axis=0)


def test_one_kind_is_the_ratio_of_sums_and_jumps_do_not_inflate_it() -> None:
    rng = np.random.default_rng(4)
    scatter, sensitivity = _scatter(rng, 4096)
    sensitivity[:, 1] = 0.0  # no prismatic joint moves the link
    scatter = rng.normal(size=4096) ** 2 * REVOLUTE**2 * sensitivity[:, 0]
    noise = joint_noise_fit(scatter, sensitivity)
    assert noise.prismatic is None and noise.revolute is not None
    inside = noise.inside
    assert noise.revolute == pytest.approx(scatter[inside].sum() / sensitivity[inside, 0].sum(),
                                           rel=1e-12)
    assert noise.words().endswith(" deg") and "mm" not in noise.words()
    jumped = scatter.copy()
    jumped[::500] *= 1e6  # a few joint jumps
    again = joint_noise_fit(jumped, sensitivity)
    assert again.revolute is not None
    assert math.sqrt(again.revolute) == pytest.approx(REVOLUTE, rel=0.05)


def test_no_moving_joint_no_noise() -> None:
    noise = joint_noise_fit(np.ones(10), np.zeros((10, 2)))
    assert noise.revolute is None and noise.prismatic is None and noise.words() == "none"


def test_stage_estimate_reports_both_kinds(tmp_path: Path, stage_urdf: str) -> None:
    """A tool face pressed on a point: the stage slides it, the wrist tilts it, z keeps contact."""
    (tmp_path / "stage.urdf").write_text(stage_urdf)
    path = tmp_path / "face.yaml"
    path.write_text(
        "lcest: 1\nrobot: stage.urdf\ncontacts:\n  - name: tool\n    link: tool\n"
        "    shape: {type: face, point: [0.05, 0.0, 0.08], normal: [0, 0, 1]}\n"
        "    environment: point\n"
    )
    geometry = load_geometry(path)
    sweep = {"x": [-0.03, 0.03], "y": [-0.03, 0.03], "rx": [-0.2, 0.2], "ry": [-0.2, 0.2]}
    truth = truth_from_dict({"lcest": 1, "sessions": [{
        "name": "top", "environment": {"point": [0.15, 0.0, 0.08]},
        "motion": {"start": {"x": 0.1}, "sweep": sweep, "solve": ["z"], "cycles": 3},
    }]})
    revolute, prismatic = [], []
    for seed in range(3):
        sim = simulate(geometry, truth, SimulationOptions(samples=50_000, noise_deg=0.02,
                                                          seed=500 + seed))
        log = JointLog(sim.stamps_ns, sim.joint_names, sim.position, None, None,
                       LogSource(path="top", format="csv"))
        contact = estimate_joint_log(log, geometry).contacts[0]
        assert contact.bias_corrected and "not trusted" not in contact.bias_note
        assert contact.joint_noise is not None and contact.joint_noise_prismatic is not None
        revolute.append(contact.joint_noise)
        prismatic.append(contact.joint_noise_prismatic)
        document = contact.to_json()
        assert document["joint_noise_deg"] == pytest.approx(math.degrees(contact.joint_noise))
        assert document["joint_noise_mm"] == pytest.approx(contact.joint_noise_prismatic * 1e3)
    # 4096 one-component pairs: a few per cent per run (measured 2-5 %); 15 % is > 3 std
    np.testing.assert_allclose(revolute, REVOLUTE, rtol=0.15)
    np.testing.assert_allclose(prismatic, PRISMATIC, rtol=0.15)


def test_bias_step_predicts_the_monte_carlo_bias_of_a_least_squares_fit() -> None:
    """bias_step (-H^-1 E[g], shared by estimate and calibrate) on a fit whose rows [cos q, sin q]
    are evaluated at noisy joint values: its bias is the Monte Carlo mean within 4 standard errors
    (too large fails as well as too small), and the bias is far beyond that error (not zero)."""
    rng = np.random.default_rng(5)
    n, runs, sigma, step = 2000, 400, 0.05, 1e-3
    truth = np.array([0.3, 0.1])
    q0 = rng.uniform(0.0, 1.0, n)

    def rows(q: np.ndarray) -> np.ndarray:
        return np.stack([np.cos(q), np.sin(q)], axis=-1)

    y = rows(q0) @ truth

    def gradient(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        a = rows(q)
        r = a @ truth - y
        return a * r[:, None], r[:, None]

    (g0, _), (g_plus, r_plus), (g_minus, r_minus) = (gradient(q0 + d) for d in (0.0, step, -step))
    curve, _ = second_difference(g0, g_plus, g_minus, r_plus, r_minus, step)
    noise = JointNoise(sigma**2, None, np.diag([1e-8, 0.0]), np.ones(n, dtype=bool))
    curvature = np.stack([curve.sum(axis=0), np.zeros(2)])
    inverse = np.linalg.inv(rows(q0).T @ rows(q0))
    predicted, covariance = bias_step(inverse, curvature, noise)
    a = rows(q0 + rng.normal(0.0, sigma, (runs, n)))
    fits = np.linalg.solve(np.einsum("rni,rnj->rij", a, a), np.einsum("rni,n->ri", a, y)[..., None])
    error = fits[..., 0] - truth
    standard_error = error.std(axis=0, ddof=1) / np.sqrt(runs)
    assert np.all(np.abs(error.mean(axis=0) - predicted) < 4.0 * standard_error)
    assert np.all(np.abs(predicted) > 10.0 * standard_error)
    # the bias is linear in the variance: a variance with variance 1e-8 gives per_kind^2 1e-8
    per_kind = predicted / sigma**2
    np.testing.assert_allclose(covariance, 1e-8 * np.outer(per_kind, per_kind), rtol=1e-12)
