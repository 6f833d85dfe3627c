"""Monte Carlo of the geometry term of estimate's std: coverage and spread against the truth.

Per case one clean active-sensing log is simulated with the TRUE shape (`lcest.simulate`).  Each
run then draws

- a geometry error ``delta ~ N(0, Sigma_g)`` in the shape parameters of
  `lcest.calib.params.shape_model` (the parameters the prior and calibrate's covariance describe)
  and hands the estimate a geometry file whose shape is the true one moved by ``delta``, with the
  same ``prior:`` / ``covariance:`` block (what a user with a ruler-measured or calibrated file
  has: the stated uncertainty describes how far the file is off);
- fresh joint noise on the clean configurations.

It compares the estimate with the true environment feature: the error's squared Mahalanobis
distance in the reported (total) covariance against the chi-square 95 % quantile (coverage of the
95 % ellipsoid, wanted 90-99 %), and per parameter the mean reported std against the spread of the
errors over the runs (wanted within 20 %).  A std that covered the joint noise only would give a
coverage near 0 and ratios of 0.01.

Cases (``--case``):

- ``puma_edge``: PUMA 560 link-3 forearm edge against a point, the ruler file's prior
  (``point: 0.03, direction_deg: 5``), sample session d's motion with joint 1 solving too;
- ``ur5_face``: UR5 (example-robot-data) flange face against a point, ``prior: {point: 0.01,
  direction_deg: 3}``, wrist joints tilting the face;
- ``ur5_plane``: UR5 probe tip (12 cm out of the flange) against a plane, ``prior: {point:
  0.01}``, shoulder and wrist sweeping;
- ``puma_calibrated``: the PUMA edge with the covariance a real ``lcest calibrate`` run on the
  five sample logs and the reference writes (full matrix, correlations), errors drawn from it;
- ``puma_calibrated_offsets``: the same with ``--joint-offsets``: the covariance covers the
  offsets of joints 1-3 too, and each run's log is off by the drawn offset errors.

Run: ``python bench/bench_geometry_std.py [--runs 200] [--case NAME ...]``; ``--overhead`` measures
the cost of the geometry term (sums kept while streaming, differences at the end) on 1000 and
100k samples instead.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import dataclasses
import logging
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from lcest.calib.params import shape_model
from scipy.stats import chi2

from lcest.estimate import estimate_joint_log
from lcest.geometry import Geometry, _shape_document, load_geometry
from lcest.geometry_std import geometry_uncertainty
from lcest.jointlog import JointLog, LogSource
from lcest.results import ContactEstimate
from lcest.shapes import canonical_sign
from lcest.simulate import SimulatedLog, SimulationOptions, simulate, truth_from_dict

HERE = Path(__file__).resolve().parent
SAMPLE_LOGS = HERE.parent / "sample_logs"
SAMPLES = 1000
NOISE_DEG = 0.02


def puma_session(name: str) -> dict[str, Any]:
    """A session of the sample truth file with joint 1 solving too (a tilted edge leaves the
    plane of motion)."""
    truth = yaml.safe_load((SAMPLE_LOGS / "puma_truth.yaml").read_text())
    session = next(s for s in truth["sessions"] if s["name"] == name)
    session["motion"]["solve"] = ["joint1", *session["motion"]["solve"]]
    return {k: v for k, v in session.items() if k != "logs"}


#: PUMA sample session d (sample_logs/puma_truth.yaml), joint 1 solving with joint 3 so that a
#: tilted edge keeps its contact.
PUMA_SESSION = puma_session("d")
#: The true sample edge (sample_logs/puma_true.yaml) with the ruler file's prior.
PUMA_TRUE = (SAMPLE_LOGS / "puma_true.yaml").read_text() + "    prior: {point: 0.03, direction_deg: 5}\n"
UR5_START = {"shoulder_pan_joint": 0.0, "shoulder_lift_joint": -1.2, "elbow_joint": 1.5,
             "wrist_1_joint": -1.9, "wrist_2_joint": -1.57, "wrist_3_joint": 0.0}
UR5_FACE = """\
lcest: 1
robot: {urdf}
contacts:
  - name: flange
    link: tool0
    shape: {{type: face, point: [0.0, 0.0, 0.0], normal: [0.0, 0.0, 1.0]}}
    environment: point
    prior: {{point: 0.01, direction_deg: 3}}
"""
UR5_FACE_SESSION = {
    "name": "face", "contact": "flange", "environment": {"touch": {}},
    "motion": {"start": UR5_START,
               "sweep": {"wrist_1_joint": [-0.3, 0.3], "wrist_2_joint": [-0.3, 0.3]},
               "solve": ["shoulder_lift_joint"], "cycles": 2},
}
UR5_PLANE = """\
lcest: 1
robot: {urdf}
contacts:
  - name: probe
    link: tool0
    shape: {{type: point, point: [0.0, 0.0, 0.12]}}
    environment: plane
    prior: {{point: 0.01}}
    sigma: 0.0003  # given: when the figures were measured, plane identifiability compared the
                   # spread with 10 sigma, and a misplaced tip's residuals (mm) failed some runs
"""
UR5_PLANE_SESSION = {
    "name": "plane", "contact": "probe", "environment": {"touch": {"normal": [0.0, 0.0, 1.0]}},
    "motion": {"start": UR5_START,
               "sweep": {"shoulder_pan_joint": [-0.3, 0.3], "wrist_1_joint": [-0.3, 0.3],
                         "wrist_2_joint": [-0.3, 0.3]},
               "solve": ["shoulder_lift_joint"], "cycles": 2},
}
#: A probe at the PUMA wrist centre (link 3) against a horizontal plane: joints 1 and 2 sweep,
#: joint 3 keeps the contact.  The tip error tilts the plane 100 times more about one in-plane axis
#: than the other, so the chart of the tilts turns with the data (see BENCHMARKS.md).
PUMA_PLANE = """\
lcest: 1
robot: puma560
contacts:
  - name: probe
    link: link3
    shape: {type: point, point: [0.0, 0.0, 0.4318]}
    environment: plane
    sigma: 0.0003
    prior: {point: 0.01}
"""
PUMA_PLANE_SESSION = {
    "name": "plane", "contact": "probe", "environment": {"touch": {"normal": [0.0, 0.0, 1.0]}},
    "motion": {"start": {"joint1": 0.2, "joint2": 0.5, "joint3": -1.2},
               "sweep": {"joint1": [-0.4, 0.4], "joint2": [-0.2, 0.2]}, "solve": ["joint3"],
               "cycles": 2},
}
CALIBRATE_LOGS = ("puma_ref.csv", "puma_b.bag", "puma_c_ros2", "puma_d.csv", "puma_e.mcap")


def ur5_urdf() -> Path:
    """The UR5 URDF of example-robot-data (the cmeel wheel puts it under cmeel.prefix/share)."""
    relative = Path("example-robot-data/robots/ur_description/urdf/ur5_robot.urdf")
    for entry in sys.path:
        for base in (Path(entry) / "cmeel.prefix" / "share", Path(entry).parent / "share"):
            if (base / relative).is_file():
                return base / relative
    raise SystemExit("example-robot-data not found: pip install example-robot-data")


@dataclass
class Case:
    name: str
    geometry: Geometry  # the TRUE shape, with the uncertainty block the runs keep
    session: dict[str, Any]


def _write(folder: Path, name: str, text: str) -> Path:
    path = folder / name
    path.write_text(text)
    return path


def calibrated_puma(folder: Path, *extra: str) -> Geometry:
    """A geometry file calibrate wrote from the five sample logs and the reference, with its
    shape replaced by the true edge (the runs move it by errors drawn from the covariance).
    ``extra``: more calibrate options (``--joint-offsets``)."""
    out = folder / f"calibrated{len(extra)}.yaml"
    subprocess.run(
        [sys.executable, "-m", "lcest.cli.main", "calibrate",
         *[str(SAMPLE_LOGS / log) for log in CALIBRATE_LOGS],
         "--geometry", str(SAMPLE_LOGS / "puma_ruler.yaml"),
         "--reference", str(SAMPLE_LOGS / "puma_reference.yaml"), "-o", str(out), *extra],
        check=True, capture_output=True,
    )
    calibrated = load_geometry(out)
    true = load_geometry(_write(folder, "puma_true.yaml", PUMA_TRUE))
    spec = dataclasses.replace(calibrated.contacts[0], shape=true.contacts[0].shape)
    return dataclasses.replace(calibrated, contacts=(spec,))


def cases(folder: Path, names: list[str]) -> list[Case]:
    made = []
    for name in names:
        if name == "puma_edge":
            made.append(Case(name, load_geometry(_write(folder, "puma.yaml", PUMA_TRUE)),
                             PUMA_SESSION))
        elif name == "ur5_face":
            text = UR5_FACE.format(urdf=ur5_urdf())
            made.append(Case(name, load_geometry(_write(folder, "face.yaml", text)),
                             UR5_FACE_SESSION))
        elif name == "ur5_plane":
            text = UR5_PLANE.format(urdf=ur5_urdf())
            made.append(Case(name, load_geometry(_write(folder, "plane.yaml", text)),
                             UR5_PLANE_SESSION))
        elif name == "puma_plane":
            made.append(Case(name, load_geometry(_write(folder, "puma_plane.yaml", PUMA_PLANE)),
                             PUMA_PLANE_SESSION))
        elif name == "puma_calibrated":
            made.append(Case(name, calibrated_puma(folder), PUMA_SESSION))
        elif name == "puma_calibrated_offsets":
            made.append(Case(name, calibrated_puma(folder, "--joint-offsets"), PUMA_SESSION))
        else:
            raise SystemExit(f"unknown case {name}")
    return made


def _joint_log(sim: SimulatedLog, position: np.ndarray) -> JointLog:
    return JointLog(stamps_ns=sim.stamps_ns, joint_names=sim.joint_names, position=position,
                    velocity=None, effort=None, source=LogSource(path="mc", format="csv"))


def error_vector(estimate: ContactEstimate, sim: SimulatedLog, geometry: Geometry,
                 q_log: np.ndarray) -> np.ndarray:
    """Estimate minus truth in the reported parameters: world xyz for a point; for a plane
    (tilt_1, tilt_2, offset) in the estimate's chart (axes from the swept points' scatter, as
    `lcest.linear.LinearAccumulator` makes them)."""
    env = sim.environment
    if estimate.position is not None:
        assert env.point is not None
        return np.asarray(estimate.position - env.point)
    assert estimate.plane is not None and env.normal is not None and env.offset is not None
    spec = geometry.contacts[0]
    robot = geometry.require_robot()
    rotations, translations = robot.frame_poses(spec.link, robot.configurations(
        _joint_log(sim, q_log), geometry.joint_names))
    points = np.einsum("nij,j->ni", rotations, spec.shape.point) + translations  # type: ignore[attr-defined]
    centroid = points.mean(axis=0)
    vectors = np.linalg.eigh(np.cov((points - centroid).T))[1]
    normal = estimate.plane[0]
    axis_1 = canonical_sign(vectors[:, 2])
    axis_2 = np.cross(normal, axis_1)
    true_normal = np.asarray(env.normal) * (1.0 if float(np.asarray(env.normal) @ normal) > 0 else -1.0)
    true_offset = float(env.offset) * (1.0 if float(np.asarray(env.normal) @ normal) > 0 else -1.0)
    scaled = true_normal / float(true_normal @ normal)
    truth = np.array([scaled @ axis_1, scaled @ axis_2,
                      true_offset / float(true_normal @ normal) - float(scaled @ centroid)])
    return -truth  # the estimate sits at zero of its own chart


def monte_carlo(case: Case, runs: int, seed: int, samples: int = SAMPLES,
                noise_deg: float = NOISE_DEG, *, resimulate: bool = False) -> dict[str, Any]:
    """Coverage of the 95 % ellipsoid and reported std / spread per parameter over ``runs``.

    ``resimulate``: the other way round, as a user meets it: the geometry file stays, the TRUE
    shape is the file's moved by ``x ~ N(0, Sigma_g)`` and every run simulates its own log with
    it (seconds per run instead of milliseconds).
    """
    spec = case.geometry.contacts[0]
    uncertainty = geometry_uncertainty(spec)
    assert uncertainty is not None
    truth = truth_from_dict({"lcest": 1, "sessions": [case.session]})
    sim = simulate(case.geometry, truth, SimulationOptions(samples=samples, noise_deg=0.0))
    # shape parameters, then calibrated joint offsets (if any), with their cross-covariance
    full = uncertainty.covariance
    if uncertainty.offsets:
        assert uncertainty.offset_covariance is not None and uncertainty.offset_cross is not None
        full = np.block([[full, uncertainty.offset_cross],
                         [uncertainty.offset_cross.T, uncertainty.offset_covariance]])
        if resimulate:
            raise SystemExit("--resimulate does not draw joint offsets")
    offset_columns = [sim.joint_names.index(j) for j in uncertainty.offsets]
    values, vectors = np.linalg.eigh(full)
    root = vectors * np.sqrt(np.clip(values, 0.0, None))
    size = uncertainty.model.size
    rng = np.random.default_rng(seed)
    errors, stds, d2 = [], [], []
    noise_rad = math.radians(noise_deg)
    for run in range(runs):
        draw = root @ rng.normal(size=len(values))
        delta, offset_error = draw[:size], draw[size:]
        moved = shape_model(spec).shape_at(delta)
        if resimulate:
            geometry = case.geometry
            shape = {k: np.asarray(v).tolist() if isinstance(v, np.ndarray) else v
                     for k, v in _shape_document(moved, None).items()}
            session = {**case.session, "shape": shape}
            sim = simulate(geometry, truth_from_dict({"lcest": 1, "sessions": [session]}),
                           SimulationOptions(samples=samples, noise_deg=noise_deg,
                                             seed=seed * 100_000 + run))
            q_log = sim.position
        else:
            geometry = dataclasses.replace(
                case.geometry, contacts=(dataclasses.replace(spec, shape=moved),))
            q_log = sim.clean_position + rng.normal(size=sim.clean_position.shape) * noise_rad
            # the calibrated offsets are off by their error: the log's joints are off by it
            q_log[:, offset_columns] += offset_error
        estimate = estimate_joint_log(_joint_log(sim, q_log), geometry).contacts[0]
        error = error_vector(estimate, sim, geometry, q_log)
        errors.append(error)
        stds.append(estimate.std)
        d2.append(float(error @ np.linalg.solve(estimate.covariance, error)))
    err, std = np.array(errors), np.array(stds)
    spread = err.std(axis=0, ddof=1)
    return {
        "case": case.name,
        "runs": runs,
        "parameters": list(estimate.parameter_names),
        "coverage": float(np.mean(np.array(d2) <= chi2.ppf(0.95, err.shape[1]))),
        "std_over_spread": (std.mean(axis=0) / spread).tolist(),
        "spread": spread.tolist(),
        "mean_std": std.mean(axis=0).tolist(),
        "mean_std_noise": float(np.mean(estimate.std_noise)),
        "source": estimate.geometry_uncertainty,
    }


def overhead(samples: int, repeats: int) -> dict[str, float]:
    """Best-of-``repeats`` CPU seconds of the whole estimate of one log (kinematics, running sums,
    errors-in-variables correction) with the geometry taken as exact and with the prior, and of
    the closed form alone from the same link poses."""
    from lcest.jointlog import CHUNK_SAMPLES
    from lcest.linear import LinearAccumulator

    folder = Path(tempfile.mkdtemp())
    geometry = load_geometry(_write(folder, "puma.yaml", PUMA_TRUE))
    spec = geometry.contacts[0]
    exact_spec = dataclasses.replace(spec, prior=None)
    exact = dataclasses.replace(geometry, contacts=(exact_spec,))
    truth = truth_from_dict({"lcest": 1, "sessions": [PUMA_SESSION]})
    sim = simulate(geometry, truth, SimulationOptions(samples=samples, noise_deg=NOISE_DEG))
    joint_log = _joint_log(sim, sim.position)
    robot = geometry.require_robot()
    rotations, translations = robot.frame_poses(
        spec.link, robot.configurations(joint_log, geometry.joint_names))

    def best(job: Any) -> float:
        times = []
        for _ in range(repeats):  # CPU time: the machine is shared, wall time drifts
            start = time.process_time()
            job()
            times.append(time.process_time() - start)
        return min(times)

    def closed_form(contact: Any) -> None:
        accumulator = LinearAccumulator(contact)
        for first in range(0, samples, CHUNK_SAMPLES):
            accumulator.update(rotations[first:first + CHUNK_SAMPLES],
                               translations[first:first + CHUNK_SAMPLES])
        accumulator.estimate()

    timings: dict[str, float] = {}
    for _ in range(2):  # interleaved, so drifting machine load hits both alike
        for label, job in (
            ("estimate exact", lambda: estimate_joint_log(joint_log, exact)),
            ("estimate prior", lambda: estimate_joint_log(joint_log, geometry)),
            ("closed form exact", lambda: closed_form(exact_spec)),
            ("closed form prior", lambda: closed_form(spec)),
        ):
            timings[label] = min(timings.get(label, math.inf), best(job))
    return timings


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--case", action="append",
                        choices=["puma_edge", "ur5_face", "ur5_plane", "puma_plane",
                                 "puma_calibrated", "puma_calibrated_offsets"])
    parser.add_argument("--overhead", action="store_true")
    parser.add_argument("--resimulate", action="store_true",
                        help="true shape drawn around the file's, one simulated log per run")
    args = parser.parse_args()
    logging.basicConfig(level=logging.ERROR)
    if args.overhead:
        for samples, repeats in ((1000, 30), (100_000, 5)):
            t = overhead(samples, repeats)
            for what in ("estimate", "closed form"):
                exact, prior = t[f"{what} exact"], t[f"{what} prior"]
                print(f"{samples:>7} samples, {what:>11}: exact {exact * 1e3:8.2f} ms, with prior "
                      f"{prior * 1e3:8.2f} ms, ratio {prior / exact:.2f}")
        return
    names = args.case or ["puma_edge", "ur5_face", "ur5_plane", "puma_plane", "puma_calibrated",
                          "puma_calibrated_offsets"]
    with tempfile.TemporaryDirectory() as folder:
        for case in cases(Path(folder), names):
            start = time.perf_counter()
            result = monte_carlo(case, args.runs, args.seed, resimulate=args.resimulate)
            ratios = ", ".join(f"{n} {r:.2f}" for n, r in zip(result["parameters"],
                                                              result["std_over_spread"]))
            spread = ", ".join(f"{s:.3g}" for s in result["spread"])
            mode = ", resimulated" if args.resimulate else ""
            print(f"{result['case']:>16} ({result['source']}{mode}, {result['runs']} runs, "
                  f"{time.perf_counter() - start:.0f} s): coverage {result['coverage']:.1%}; "
                  f"std/spread {ratios}; spread {spread}; noise-only std ~{result['mean_std_noise']:.2g}")


if __name__ == "__main__":
    main()
