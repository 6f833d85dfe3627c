"""Monte Carlo of calibrate's reported std: z-scores and empirical spread over seeded sets.

Each set simulates the PUMA 560 link-3 forearm-edge sessions with `lcest.simulate` (fresh joint
noise per set), calibrates them from the ruler geometry (leave-one-out off) and compares every
shape parameter and every log's contact point with the truth: z = (estimate - truth) / reported
std.  A correct std gives z-scores of mean ~0 and spread ~1 (for R sets the spread itself is known
to about 1 / sqrt(2 (R - 1)): +-0.14 at 95 % for 100 sets).

Two sets of sessions:

- ``samples``: the five sessions of the bundled sample logs (sample_logs/puma_truth.yaml, ruler
  geometry sample_logs/puma_ruler.yaml), 1200 samples at 0.02 deg by default;
- ``tests``: the four sessions of tests/calib/conftest.py (sweep +-0.3 rad), 1000 samples.

With ``--reference`` the first (``samples``) or last (``tests``) log gets a reference point: the
true point plus seeded noise of its 2 mm std, redrawn per set.

Calibrate whitens every sample's residual by its joint-noise covariance by default
(calib.whitening); ``--plain`` switches that off, and ``--compare`` calibrates every set both ways
(the same simulated logs) and prints the whitened spread over the plain one per parameter.

Run: ``python bench/bench_calibrate_std.py --set samples --runs 100 [--no-reference] [--compare]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import logging
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from bench_calibrate import GEOMETRY  # the same ruler/true geometry file as the speed benchmark

HERE = Path(__file__).resolve().parent
SAMPLE_LOGS = HERE.parent / "sample_logs"
REFERENCE_STD = 0.002  # m per axis
TRUE_POINT = np.array([0.06, -0.045, 0.0])  # link-3 frame, m (both sets)
TRUE_DIRECTION = np.array([0.0, 0.0, 1.0])
TEST_CONFIGS = [(0.0, -0.5, 2.6), (0.4, -0.3, 2.9), (-0.5, -0.6, 2.4), (0.9, -0.4, 2.7)]
TEST_ALONG = [0.12, 0.33, 0.2, 0.28]


def true_offsets(shape: Any) -> np.ndarray:
    """The true edge in the calibration's parameters (point.x, point.y, direction.x, direction.y):
    its crossing of the plane through the nominal point across the nominal direction, and the
    tangents of its tilt."""
    u0 = np.asarray(shape.nominal.direction, dtype=np.float64)
    u0 = u0 / np.linalg.norm(u0)
    p0 = np.asarray(shape.nominal.point, dtype=np.float64)
    crossing = TRUE_POINT + (p0 - TRUE_POINT) @ u0 / (TRUE_DIRECTION @ u0) * TRUE_DIRECTION
    scale = 1.0 / (TRUE_DIRECTION @ u0)
    return np.array([(crossing - p0) @ shape.e1, (crossing - p0) @ shape.e2,
                     scale * (TRUE_DIRECTION @ shape.e1), scale * (TRUE_DIRECTION @ shape.e2)])


def _setup(which: str, folder: Path) -> tuple[Any, Any, list[tuple[str, Any]]]:
    """True and ruler geometry and (name, truth, session name) of each log."""
    from lcest.geometry import load_geometry
    from lcest.simulate import load_truth, truth_from_dict

    if which == "samples":
        truth = load_truth(SAMPLE_LOGS / "puma_truth.yaml")
        logs = [(s.name, truth) for s in truth.sessions]
        return (load_geometry(SAMPLE_LOGS / "puma_true.yaml"),
                load_geometry(SAMPLE_LOGS / "puma_ruler.yaml"), logs)
    (folder / "true.yaml").write_text(
        GEOMETRY.format(point=TRUE_POINT.tolist(), direction=TRUE_DIRECTION.tolist()))
    (folder / "ruler.yaml").write_text(
        GEOMETRY.format(point=[0.085, -0.035, 0.02], direction=[0.0523, 0.02, 0.998]))
    logs = []
    for k, ((j1, j2, j3), along) in enumerate(zip(TEST_CONFIGS, TEST_ALONG)):
        logs.append((f"session{k}", truth_from_dict({"lcest": 1, "sessions": [{
            "name": f"session{k}", "environment": {"touch": {"along": along}},
            "motion": {"start": {"joint1": j1, "joint2": j2, "joint3": j3},
                       "sweep": {"joint2": [-0.3, 0.3]}, "solve": ["joint3"]},
        }]})))
    return load_geometry(folder / "true.yaml"), load_geometry(folder / "ruler.yaml"), logs


def monte_carlo(which: str, runs: int, samples: int, noise_deg: float, reference: bool,
                seed: int, correct_bias: bool = True, whiten: bool = True,
                plain: dict[str, Any] | None = None) -> dict[str, Any]:
    """The Monte Carlo (see the module docstring); with ``plain`` (an empty dict) the same sets
    calibrated without whitening too, filled in like the returned one."""
    from lcest.calib.calibrate import CalibrationOptions, calibrate
    from lcest.calib.problem import ReferencePoint
    from lcest.calib.sessions import session_from_joint_log

    from lcest.jointlog import JointLog, LogSource
    from lcest.simulate import SimulationOptions, simulate

    with tempfile.TemporaryDirectory() as tmp:
        true, ruler, logs = _setup(which, Path(tmp))
    ref_index = 0 if which == "samples" else len(logs) - 1
    z, error, std, bias, point_z = [], [], [], [], []
    labels: list[str] = []
    held: list[bool] = []
    plain_error: list[np.ndarray] = []
    plain_std: list[np.ndarray] = []
    for run in range(runs):
        sessions, points = [], []
        for k, (name, truth) in enumerate(logs):
            sim = simulate(true, truth, SimulationOptions(
                samples=samples, noise_deg=noise_deg, seed=seed + 10 * run + k), session=name)
            log = JointLog(sim.stamps_ns, sim.joint_names, sim.position, None, None,
                           LogSource(path=name, format="csv"))
            sessions.append(session_from_joint_log(log, ruler, name=name))
            points.append(np.asarray(sim.environment.point, dtype=np.float64))
        refs = []
        if reference:
            noise = np.random.default_rng(seed + 10 * run + 9).normal(size=3) * REFERENCE_STD
            refs = [ReferencePoint(logs[ref_index][0], "forearm_edge", points[ref_index] + noise,
                                   REFERENCE_STD)]
        result = calibrate(ruler.contacts, sessions, refs,
                           CalibrationOptions(leave_one_out=False, correct_bias=correct_bias,
                                              whiten=whiten))
        if plain is not None:
            other = calibrate(ruler.contacts, sessions, refs,
                              CalibrationOptions(leave_one_out=False, correct_bias=correct_bias,
                                                 whiten=False))
            plain_error.append(np.array([p.offset for p in other.parameters])
                               - true_offsets(other.shapes[0]))
            plain_std.append(np.array([p.std for p in other.parameters]))
        e = np.array([p.offset for p in result.parameters]) - true_offsets(result.shapes[0])
        s = np.array([p.std for p in result.parameters])
        error.append(e)
        std.append(s)
        z.append(e / s)
        bias.append([p.bias for p in result.parameters])
        point_z.append([(lg.after - p) / lg.after_std for lg, p in zip(result.logs, points)])
        labels = [p.label.split(".", 1)[1] for p in result.parameters]
        held = [p.held for p in result.parameters]
    if plain is not None:
        plain.update({"error": np.array(plain_error), "std": np.array(plain_std)})
    return {"labels": labels, "held": held, "z": np.array(z), "error": np.array(error),
            "std": np.array(std), "bias": np.array(bias), "point_z": np.array(point_z)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--set", choices=("samples", "tests"), default="samples")
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--samples", type=int, default=None, help="per log (1200 / 1000)")
    parser.add_argument("--noise-deg", type=float, default=0.02)
    parser.add_argument("--reference", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--no-correction", action="store_true", help="correct_bias=False")
    parser.add_argument("--seed", type=int, default=30000)
    parser.add_argument("--plain", action="store_true", help="whiten=False (plain residuals)")
    parser.add_argument("--compare", action="store_true",
                        help="every set also calibrated plain: spread whitened / plain")
    args = parser.parse_args()
    logging.disable(logging.WARNING)
    samples = args.samples or (1200 if args.set == "samples" else 1000)
    start = time.perf_counter()
    plain: dict[str, Any] | None = {} if args.compare else None
    mc = monte_carlo(args.set, args.runs, samples, args.noise_deg, args.reference, args.seed,
                     not args.no_correction, not args.plain, plain)
    elapsed = time.perf_counter() - start
    print(f"{args.set}: {args.runs} sets x {len(mc['point_z'][0])} logs x {samples} samples at "
          f"{args.noise_deg} deg, reference {'on' if args.reference else 'off'}, "
          f"{'plain' if args.plain else 'whitened'}, {elapsed:.0f} s")
    print(f"{'parameter':<14}{'held':>5}{'mean z':>8}{'sd z':>7}{'spread':>10}{'mean std':>10}"
          f"{'ratio':>7}{'bias/std':>9}   (spread and std in mm or mrad)")
    spread = np.std(mc["error"], axis=0, ddof=1)
    reported = np.mean(mc["std"], axis=0)
    for k, label in enumerate(mc["labels"]):
        print(f"{label:<14}{'yes' if mc['held'][k] else '':>5}{np.mean(mc['z'][:, k]):8.2f}"
              f"{np.std(mc['z'][:, k], ddof=1):7.2f}{spread[k] * 1e3:10.3f}{reported[k] * 1e3:10.3f}"
              f"{spread[k] / reported[k]:7.2f}"
              f"{np.median(np.abs(mc['bias'][:, k]) / mc['std'][:, k]):9.2f}")
    pz = mc["point_z"]
    sd = np.std(pz, axis=0, ddof=1)
    for axis, name in enumerate("xyz"):
        finite = sd[:, axis][sd[:, axis] > 0.1]  # axes set by a prior alone show ~0
        text = f"{finite.min():.2f}..{finite.max():.2f}" if finite.size else "-"
        print(f"contact points world {name}: mean z {np.mean(pz[:, :, axis], axis=0).min():+.2f}.."
              f"{np.mean(pz[:, :, axis], axis=0).max():+.2f}, sd z {text}")
    if plain is not None:
        other = np.std(plain["error"], axis=0, ddof=1)
        print(f"{'plain':<14}{'':>5}{'':>8}{'':>7}{'spread':>10}{'mean std':>10}{'ratio':>7}"
              f"{'white/plain':>12}")
        for k, label in enumerate(mc["labels"]):
            print(f"{label:<14}{'':>5}{'':>8}{'':>7}{other[k] * 1e3:10.3f}"
                  f"{np.mean(plain['std'][:, k]) * 1e3:10.3f}"
                  f"{other[k] / np.mean(plain['std'][:, k]):7.2f}{spread[k] / other[k]:12.3f}")


if __name__ == "__main__":
    main()
