"""Monte Carlo of the efficient (weighted) closed form against the Cramer-Rao bound.

Per session one clean active-sensing log is simulated with the true geometry (`lcest.simulate`);
each seeded run adds fresh joint noise (``--noise-deg`` on every joint) and estimates it twice in
the same run: the weighted closed form (`lcest.weights`, today's default) and the paper's
unweighted one (``EstimateOptions(weighted=False)``), both with the errors-in-variables
correction as a user gets it.  Per parameter it reports

- ``new/crlb``: the Monte Carlo spread of the weighted estimate over the mean reported bound
  (``crlb_std``; wanted within 5 %),
- ``old/crlb``: the unweighted estimate's spread over the same bound,
- ``std/spread``: the weighted estimate's mean reported std over its spread (wanted within 15 %),
- ``cover``: the share of runs whose error lies in the reported 95 % ellipsoid (wanted 90-99 %).

Sessions: the five PUMA sample sessions (sample_logs/puma_truth.yaml, link-3 edge against a
point), session d with joint 1 solving too (the edge leaves the plane of motion), a PUMA probe
against a plane, and on the UR5 and the Panda (example-robot-data) a flange face and an edge
against a point and a probe against a plane, plus a UR5 probe against a wall (the one session
whose per-sample variance changes much along the sweep: about 6x).

``--cost SAMPLES`` measures instead the CPU time of the weighted and the unweighted estimate of
one simulated PUMA log in the same run (best of 3) and their ratio.

Run: ``nice python bench/bench_efficiency.py [--runs 200] [--samples 1000] [--session NAME ...]``.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse
import json
import logging
import math
import re
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from scipy.stats import chi2

from lcest.estimate import EstimateOptions, estimate_joint_log
from lcest.geometry import Geometry, load_geometry
from lcest.jointlog import JointLog, LogSource
from lcest.results import ContactEstimate
from lcest.simulate import SimulatedLog, SimulationOptions, simulate, truth_from_dict

HERE = Path(__file__).resolve().parent
SAMPLE_LOGS = HERE.parent / "sample_logs"


def robot_urdf(relative: str) -> Path:
    """A URDF of example-robot-data (the cmeel wheel puts it under cmeel.prefix/share)."""
    for entry in sys.path:
        base = Path(entry) / "cmeel.prefix" / "share" / "example-robot-data" / "robots"
        if (base / relative).is_file():
            return base / relative
    raise SystemExit("example-robot-data not found: pip install example-robot-data")


def puma_session(name: str, *, joint1_solves: bool = False) -> dict[str, Any]:
    truth = yaml.safe_load((SAMPLE_LOGS / "puma_truth.yaml").read_text())
    session = next(s for s in truth["sessions"] if s["name"] == name)
    if joint1_solves:
        session["motion"]["solve"] = ["joint1", *session["motion"]["solve"]]
    return {k: v for k, v in session.items() if k != "logs"}


def contact_file(robot: str, link: str, shape: str, environment: str) -> str:
    return (f"lcest: 1\nrobot: {robot}\ncontacts:\n  - name: c\n    link: {link}\n"
            f"    shape: {shape}\n    environment: {environment}\n")


UR5_START = {"shoulder_pan_joint": 0.0, "shoulder_lift_joint": -1.2, "elbow_joint": 1.5,
             "wrist_1_joint": -1.9, "wrist_2_joint": -1.57, "wrist_3_joint": 0.0}
PANDA_START = {"panda_joint1": 0.0, "panda_joint2": -0.3, "panda_joint3": 0.0,
               "panda_joint4": -2.0, "panda_joint5": 0.0, "panda_joint6": 1.8,
               "panda_joint7": 0.8, "panda_finger_joint1": 0.02}


def touch_session(start: dict[str, float], sweep: dict[str, list[float]], solve: list[str],
                  plane: bool = False) -> dict[str, Any]:
    return {"name": "s", "contact": "c",
            "environment": {"touch": {"normal": [0.0, 0.0, 1.0]} if plane else {}},
            "motion": {"start": start, "sweep": sweep, "solve": solve, "cycles": 2}}


def sessions() -> dict[str, tuple[str, dict[str, Any]]]:
    """name -> (geometry YAML text, truth session)."""
    puma_edge = (SAMPLE_LOGS / "puma_true.yaml").read_text()
    ur5 = robot_urdf("ur_description/urdf/ur5_robot.urdf")
    panda = robot_urdf("panda_description/urdf/panda.urdf")
    ur5_wrist = {"wrist_1_joint": [-0.3, 0.3], "wrist_2_joint": [-0.3, 0.3]}
    panda_wrist = {"panda_joint6": [-0.3, 0.3], "panda_joint5": [-0.3, 0.3]}
    made: dict[str, tuple[str, dict[str, Any]]] = {
        f"puma_{name}_edge": (puma_edge, puma_session(name)) for name in ("ref", "b", "c", "d", "e")
    }
    made["puma_d_tilted_edge"] = (puma_edge, puma_session("d", joint1_solves=True))
    made["puma_plane"] = (
        contact_file("puma560", "link3", "{type: point, point: [0.0, 0.0, 0.4318]}", "plane"),
        touch_session({"joint1": 0.2, "joint2": 0.5, "joint3": -1.2},
                      {"joint1": [-0.4, 0.4], "joint2": [-0.2, 0.2]}, ["joint3"], plane=True))
    made["ur5_face"] = (
        contact_file(str(ur5), "tool0", "{type: face, point: [0, 0, 0], normal: [0, 0, 1]}",
                     "point"),
        touch_session(UR5_START, ur5_wrist, ["shoulder_lift_joint"]))
    made["ur5_edge"] = (
        contact_file(str(ur5), "tool0", "{type: edge, point: [0, 0.03, 0], direction: [1, 0, 0]}",
                     "point"),
        touch_session(UR5_START, ur5_wrist, ["shoulder_lift_joint", "elbow_joint"]))
    made["ur5_plane"] = (
        contact_file(str(ur5), "tool0", "{type: point, point: [0, 0, 0.12]}", "plane"),
        touch_session(UR5_START, {"shoulder_pan_joint": [-0.3, 0.3], **ur5_wrist},
                      ["shoulder_lift_joint"], plane=True))
    # a wall: the pan joint moves the probe along the wall at one end of the sweep and into it
    # at the other, so the height variance changes about 6x along the sweep
    made["ur5_wall"] = (
        contact_file(str(ur5), "tool0", "{type: point, point: [0, 0, 0.12]}", "plane"),
        {"name": "s", "contact": "c", "environment": {"touch": {"normal": [1.0, 0.0, 0.0]}},
         "motion": {"start": UR5_START,
                    "sweep": {"shoulder_pan_joint": [-0.6, 0.6], "wrist_1_joint": [-0.3, 0.3]},
                    "solve": ["shoulder_lift_joint", "elbow_joint"], "cycles": 2}})
    made["panda_face"] = (
        contact_file(str(panda), "panda_link8", "{type: face, point: [0, 0, 0], normal: [0, 0, 1]}",
                     "point"),
        touch_session(PANDA_START, panda_wrist, ["panda_joint4"]))
    made["panda_edge"] = (
        contact_file(str(panda), "panda_link8",
                     "{type: edge, point: [0, 0.03, 0], direction: [1, 0, 0]}", "point"),
        touch_session(PANDA_START, panda_wrist, ["panda_joint4", "panda_joint2"]))
    made["panda_plane"] = (
        contact_file(str(panda), "panda_link8", "{type: point, point: [0, 0, 0.1]}", "plane"),
        touch_session(PANDA_START, {"panda_joint1": [-0.3, 0.3], **panda_wrist},
                      ["panda_joint4"], plane=True))
    return made


def _joint_log(sim: SimulatedLog, position: np.ndarray) -> JointLog:
    return JointLog(stamps_ns=sim.stamps_ns, joint_names=sim.joint_names, position=position,
                    velocity=None, effort=None, source=LogSource(path="mc", format="csv"))


_NUMBER = re.compile(r"[-+]?\d+\.\d+")


def error_vector(estimate: ContactEstimate, sim: SimulatedLog) -> np.ndarray:
    """Estimate minus truth in the reported parameters: world xyz for a point; for a plane
    (tilt_1, tilt_2, offset) in the estimate's own chart (axes and pivot from its message)."""
    env = sim.environment
    if estimate.position is not None:
        return np.asarray(estimate.position - np.asarray(env.point))
    assert estimate.plane is not None and env.normal is not None and env.offset is not None
    numbers = [float(v) for v in _NUMBER.findall(estimate.message)]
    axis_1, axis_2, pivot = (np.array(numbers[i:i + 3]) for i in (0, 3, 6))
    normal = estimate.plane[0]
    # the message rounds: put the axes back in the plane and the pivot on it (the chart's axes
    # are normal to the estimate's normal, its pivot the fitted centroid, on the plane)
    axis_1 = axis_1 - (axis_1 @ normal) * normal
    axis_1 /= np.linalg.norm(axis_1)
    axis_2 = np.cross(normal, axis_1)
    pivot = pivot + (float(estimate.plane[1]) - float(normal @ pivot)) * normal
    side = 1.0 if float(np.asarray(env.normal) @ normal) > 0 else -1.0
    true_normal, true_offset = side * np.asarray(env.normal), side * float(env.offset)
    scaled = true_normal / float(true_normal @ normal)
    truth = np.array([scaled @ axis_1, scaled @ axis_2,
                      (true_offset - float(true_normal @ pivot)) / float(true_normal @ normal)])
    return -truth  # the estimate sits at zero of its own chart


def monte_carlo(name: str, geometry: Geometry, session: dict[str, Any], runs: int, samples: int,
                noise_deg: float, seed: int) -> dict[str, Any]:
    truth = truth_from_dict({"lcest": 1, "sessions": [session]})
    sim = simulate(geometry, truth, SimulationOptions(samples=samples, noise_deg=0.0))
    rng = np.random.default_rng(seed)
    new_err, old_err, stds, bounds, d2 = [], [], [], [], []
    noise = math.radians(noise_deg)
    for _ in range(runs):
        q = sim.clean_position + rng.normal(size=sim.clean_position.shape) * noise
        joint_log = _joint_log(sim, q)
        new = estimate_joint_log(joint_log, geometry).contacts[0]
        old = estimate_joint_log(joint_log, geometry, EstimateOptions(weighted=False)).contacts[0]
        assert new.identifiable and new.crlb_std is not None, new.identifiability
        error = error_vector(new, sim)
        new_err.append(error)
        old_err.append(error_vector(old, sim))
        stds.append(new.std)
        bounds.append(new.crlb_std)
        d2.append(float(error @ np.linalg.solve(new.covariance, error)))
    new_spread = np.array(new_err).std(axis=0, ddof=1)
    old_spread = np.array(old_err).std(axis=0, ddof=1)
    bound = np.array(bounds).mean(axis=0)
    return {
        "session": name,
        "shape": f"{new.shape_type}-{new.environment}",
        "runs": runs,
        "samples": samples,
        "parameters": list(new.parameter_names),
        "new_over_crlb": (new_spread / bound).tolist(),
        "old_over_crlb": (old_spread / bound).tolist(),
        "std_over_spread": (np.array(stds).mean(axis=0) / new_spread).tolist(),
        "coverage": float(np.mean(np.array(d2) <= chi2.ppf(0.95, len(bound)))),
    }


def cost(samples: int, repeats: int) -> dict[str, float]:
    """Best-of-``repeats`` CPU seconds of the whole estimate of one ``samples``-sample PUMA log
    (kinematics, sums, bias correction, misfit test), weighted and unweighted, and their ratio."""
    import time

    folder = Path(tempfile.mkdtemp())
    path = folder / "puma.yaml"
    path.write_text((SAMPLE_LOGS / "puma_true.yaml").read_text())
    geometry = load_geometry(path)
    truth = truth_from_dict({"lcest": 1, "sessions": [puma_session("b")]})
    sim = simulate(geometry, truth, SimulationOptions(samples=samples, noise_deg=0.02, seed=1))
    joint_log = _joint_log(sim, sim.position)
    best = {True: math.inf, False: math.inf}
    for _ in range(repeats):
        for weighted in (False, True):
            start = time.process_time()
            estimate_joint_log(joint_log, geometry, EstimateOptions(weighted=weighted))
            best[weighted] = min(best[weighted], time.process_time() - start)
    return {"samples": samples, "unweighted_s": best[False], "weighted_s": best[True],
            "ratio": best[True] / best[False]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--noise-deg", type=float, default=0.02)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--session", action="append", help="run only these sessions")
    parser.add_argument("--json", type=Path, help="also write the rows here")
    parser.add_argument("--cost", type=int, metavar="SAMPLES",
                        help="instead: CPU time of the weighted and unweighted estimate of one log")
    args = parser.parse_args()
    logging.disable(logging.WARNING)
    if args.cost:
        print(json.dumps(cost(args.cost, 3)))
        return
    folder = Path(tempfile.mkdtemp())
    rows = []
    print(f"{'session':22} {'pair':12} {'new/crlb':>20} {'old/crlb':>20} {'std/spread':>20} cover")
    for index, (name, (text, session)) in enumerate(sessions().items()):
        if args.session and name not in args.session:
            continue
        path = folder / f"{name}.yaml"
        path.write_text(text)
        row = monte_carlo(name, load_geometry(path), session, args.runs, args.samples,
                          args.noise_deg, args.seed * 1000 + index)
        rows.append(row)

        def cells(values: list[float]) -> str:
            return " ".join(f"{v:6.3f}" for v in values)

        print(f"{name:22} {row['shape']:12} {cells(row['new_over_crlb']):>20} "
              f"{cells(row['old_over_crlb']):>20} {cells(row['std_over_spread']):>20} "
              f"{row['coverage']:.3f}", flush=True)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
