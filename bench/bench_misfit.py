"""The misfit gate (lcest.fit): false alarms with the true geometry, detection of a wrong one.

Cases: the PUMA 560 forearm edge against an arm-rest point (sample sessions ``b`` and ``c``), and
on a UR5 from example-robot-data a face of the forearm against a point and a probe on the tool
against a plane.  Each case's clean contact motion is simulated once (`lcest.simulate`, noise 0);
each run adds seeded joint noise and estimates with `lcest.estimate.estimate_joint_log` (the
streamed running sums and their reservoir of sample pairs, as ``lcest estimate`` does).

* False alarms: runs with the TRUE geometry whose fit test fails (must be below 1 %), with white
  joint noise of ``--noise-deg`` (the residual noise is heteroscedastic already: the lever arms
  change along the sweep), and with a noise std that itself ramps from half to twice that along
  the log ("ramp": heteroscedastic in time as well).  ``--long`` adds runs of a long log, where
  the test uses the reservoir's subset of pairs.
* "stated": white noise, with ``--joint-noise`` stated at its true value, so that the residuals'
  size is tested too (z of that test reported).
* Detection: the geometry changed by an error of ``size`` in a direction the motion observes.
  An error is a shape-point offset (link frame) plus, for an edge or a face, a tilt of its
  direction or normal expressed as the displacement it makes at the contact point; the observed
  directions are the right singular vectors of the map from error to noise-free residual (after
  the environment is refitted) whose residual rms is at least `OBSERVED` of the error (offsets
  along an infinite edge or within a face are gauges, confounded ones leave nothing: section 1 of
  issue 12 covers those).  Detection rate = runs whose test fails, per size.

    OPENBLAS_NUM_THREADS=1 python bench/bench_misfit.py                # 200 false-alarm runs
    OPENBLAS_NUM_THREADS=1 python bench/bench_misfit.py --runs 50 --detect-runs 20 --json
    OPENBLAS_NUM_THREADS=1 python bench/bench_misfit.py --runs 0 --long 0 --calibrate-runs 40

``--calibrate-runs``: calibrate's per-log check (at `lcest.fit.CALIBRATE_ALPHA`) on seeded
calibrations of the five sample sessions from the ruler geometry, with a noisy reference, at
``--noise-deg`` and at 0.15 deg: logs left out or failing although every log is good.
"""

from __future__ import annotations

import argparse
import json
import math
import site
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

#: An error direction counts as observed when, with noise-free joints, it leaves a residual rms of
#: at least this fraction of its size after the environment feature is refitted.
OBSERVED = 0.02
SIZES_MM = (0.25, 0.5, 1.0, 2.0, 3.0, 5.0, 10.0)

UR5_GEOMETRY = """\
lcest: 1
robot: {urdf}
contacts:
  - name: forearm_face
    link: forearm_link
    shape: {{type: face, point: [0.045, 0.0, 0.1], normal: [1, 0, 0]}}
    environment: point
  - name: probe
    link: tool0
    shape: {{type: point, point: [0.0, 0.0, 0.1]}}
    environment: plane
"""
UR5_SESSIONS: dict[str, dict[str, Any]] = {
    "forearm_face": {
        "contact": "forearm_face", "environment": {"touch": {"link_point": [0.045, 0.0, 0.25]}},
        "motion": {"start": {"shoulder_pan_joint": 0.2, "shoulder_lift_joint": -1.0,
                             "elbow_joint": 1.5},
                   "sweep": {"shoulder_pan_joint": [-0.2, 0.2], "shoulder_lift_joint": [-0.15, 0.15]},
                   "solve": ["elbow_joint"], "cycles": 2},
    },
    "probe": {
        "contact": "probe", "environment": {"touch": {"normal": [0, 0, 1]}},
        "motion": {"start": {"shoulder_lift_joint": -1.2, "elbow_joint": 1.8,
                             "wrist_1_joint": -2.2, "wrist_2_joint": -1.57},
                   "sweep": {"shoulder_pan_joint": [-0.3, 0.3], "wrist_2_joint": [-0.2, 0.2]},
                   "solve": ["shoulder_lift_joint", "elbow_joint"], "cycles": 2},
    },
}


@dataclass(frozen=True)
class Case:
    name: str
    geometry: Any
    contact: str
    clean: Any  # SimulatedLog


def ur5_urdf() -> Path:
    """The UR5 URDF of example-robot-data (a cmeel package: data under cmeel.prefix/share)."""
    for folder in [*site.getsitepackages(), site.getusersitepackages()]:
        path = (Path(folder) / "cmeel.prefix/share/example-robot-data/robots/ur_description/urdf"
                / "ur5_robot.urdf")
        if path.is_file():
            return path
    raise SystemExit("example-robot-data is not installed: pip install example-robot-data")


def cases(samples: int, folder: Path) -> list[Case]:
    from lcest.demo import samples_dir
    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, load_truth, simulate, truth_from_dict

    clean = SimulationOptions(samples=samples, noise_deg=0.0, seed=0)
    puma = load_geometry(samples_dir() / "puma_true.yaml")
    truth = load_truth(samples_dir() / "puma_truth.yaml")
    out = [Case(f"PUMA edge-point {s}", puma, "forearm_edge",
                simulate(puma, truth, clean, session=s)) for s in ("b", "c")]
    (folder / "ur5.yaml").write_text(UR5_GEOMETRY.format(urdf=ur5_urdf()))
    ur5 = load_geometry(folder / "ur5.yaml")
    for contact, session in UR5_SESSIONS.items():
        kind = ur5.contact(contact)
        out.append(Case(f"UR5 {kind.shape.type}-{kind.environment}", ur5, contact,
                        simulate(ur5, truth_from_dict({"lcest": 1, "sessions": [session]}), clean)))
    return out


def joint_log(case: Case, position: np.ndarray) -> Any:
    from lcest.jointlog import JointLog, LogSource

    return JointLog(stamps_ns=case.clean.stamps_ns, joint_names=case.clean.joint_names,
                    position=position, velocity=None, effort=None,
                    source=LogSource(path=case.name, format="csv"))


def estimate(case: Case, geometry: Any, position: np.ndarray,
             joint_noise: float | None = None) -> Any:
    from lcest.estimate import EstimateOptions, estimate_joint_log

    result = estimate_joint_log(joint_log(case, position), geometry,
                                EstimateOptions(contact=case.contact, joint_noise=joint_noise))
    return result.contacts[0]


def noisy(case: Case, rng: np.random.Generator, noise_deg: float, ramp: bool) -> np.ndarray:
    clean = case.clean.clean_position
    scale = np.full(len(clean), math.radians(noise_deg))
    if ramp:  # half the noise at the start, twice it at the end
        scale *= np.geomspace(0.5, 2.0, len(clean))
    return np.asarray(clean + rng.normal(size=clean.shape) * scale[:, None])


def false_alarms(case: Case, runs: int, noise_deg: float, ramp: bool, seed: int,
                 stated: float | None = None) -> dict[str, Any]:
    """With ``stated``: ``--joint-noise stated`` too (z of the rms test reported)."""
    rng = np.random.default_rng(seed)
    z, failed = [], 0
    for _ in range(runs):
        contact = estimate(case, case.geometry, noisy(case, rng, noise_deg, ramp), stated)
        assert contact.fit is not None
        z.append(contact.fit.statistic if stated is None else contact.fit.rms.statistic)
        failed += not contact.fit.consistent
    values = np.array(z)
    return {"runs": runs, "false_alarms": failed, "rate": failed / runs,
            "z_mean": float(values.mean()), "z_std": float(values.std(ddof=1)),
            "z_max": float(values.max()), "pairs": contact.fit.pairs}


def perturbed(case: Case, error: np.ndarray, lever: float) -> Any:
    """The geometry with the contact's shape changed by ``error`` (m): its first three entries
    move the shape point (link frame); the other two tilt an edge's direction or a face's normal
    about the two axes normal to it by ``error / lever`` rad (a displacement of ``error`` at the
    contact, ``lever`` from the shape point)."""
    spec = case.geometry.contact(case.contact)
    changes: dict[str, Any] = {"point": np.asarray(spec.shape.point) + error[:3]}
    field = {"edge": "direction", "face": "normal"}.get(spec.shape.type)
    if field is not None:
        axis = np.asarray(getattr(spec.shape, field), dtype=float)
        first = np.cross(axis, np.eye(3)[int(np.argmin(np.abs(axis)))])
        first /= np.linalg.norm(first)
        second = np.cross(axis, first)
        tilted = axis + (error[3] * first + error[4] * second) / lever
        changes[field] = tilted / np.linalg.norm(tilted)
    shape = replace(spec.shape, **changes)
    contacts = tuple(replace(c, shape=shape) if c.name == case.contact else c
                     for c in case.geometry.contacts)
    return replace(case.geometry, contacts=contacts)


def error_modes(case: Case) -> list[tuple[str, np.ndarray, float, float]]:
    """The geometry errors the motion observes: the right singular vectors of the map from a
    shape error (point offset, tilt as a displacement at the contact) to the noise-free residuals
    after the environment is refitted, with a residual rms per error of at least `OBSERVED`.

    Each: (words, unit error vector, residual rms per metre of error, lever of the tilts).
    """
    from lcest.fit import residual_vectors

    spec = case.geometry.contact(case.contact)
    clean = case.clean.clean_position
    truth = estimate(case, case.geometry, clean)
    field = {"edge": "direction", "face": "normal"}.get(spec.shape.type)
    lever = 0.0
    if field is not None and truth.link_point is not None:
        lever = float(np.linalg.norm(truth.link_point - np.asarray(spec.shape.point)))
    count = 5 if lever > 0.01 else 3
    robot = case.geometry.require_robot()
    q = robot.configurations(joint_log(case, clean), case.geometry.joint_names)
    poses = robot.frame_poses(spec.link, q)
    step = 1e-3
    columns = []
    for j in range(count):
        error = np.zeros(5)
        error[j] = step
        geometry = perturbed(case, error, max(lever, 1e-9))
        contact = estimate(case, geometry, clean)
        columns.append(residual_vectors(geometry.contact(case.contact), contact, *poses).ravel()
                       / step)
    _, values, vectors = np.linalg.svd(np.column_stack(columns), full_matrices=False)
    names = ["point x", "point y", "point z", "tilt 1", "tilt 2"]
    out = []
    for value, vector in zip(values, vectors):
        share = float(value / math.sqrt(len(clean)))
        if share < OBSERVED:
            continue
        unit = np.zeros(5)
        unit[:count] = vector
        words = " ".join(f"{unit[k]:+.2f} {names[k]}" for k in range(count) if abs(unit[k]) > 0.05)
        out.append((words, unit, share, lever))
    return out


def detection(case: Case, runs: int, noise_deg: float, seed: int) -> list[dict[str, Any]]:
    rows = []
    for words, unit, share, lever in error_modes(case):
        rates = {}
        for size in SIZES_MM:
            geometry = perturbed(case, size * 1e-3 * unit, max(lever, 1e-9))
            rng = np.random.default_rng(seed)
            hits = 0
            for _ in range(runs):
                contact = estimate(case, geometry, noisy(case, rng, noise_deg, False))
                assert contact.fit is not None
                hits += not contact.fit.consistent
            rates[size] = hits / runs
        rows.append({"error": words, "residual_share": share, "lever": lever, "rates": rates,
                     "runs": runs})
    return rows


def calibrate_false_alarms(runs: int, samples: int, noise_deg: float, seed: int) -> dict[str, Any]:
    """Seeded calibrations of the five sample sessions (ruler geometry, the reference of session
    ref): logs whose check fails after the fit (left out, or failing the gate)."""
    from lcest.calib.calibrate import CalibrationOptions, calibrate
    from lcest.calib.problem import ReferencePoint
    from lcest.calib.sessions import session_from_joint_log

    from lcest.demo import samples_dir
    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, load_truth, simulate

    true = load_geometry(samples_dir() / "puma_true.yaml")
    ruler = load_geometry(samples_dir() / "puma_ruler.yaml")
    truth = load_truth(samples_dir() / "puma_truth.yaml")
    clean = [simulate(true, truth, SimulationOptions(samples=samples, noise_deg=0.0), session=s.name)
             for s in truth.sessions]
    reference = np.asarray(truth.session("ref").environment.point)  # type: ignore[union-attr]
    rng = np.random.default_rng(seed)
    checked = failed = excluded = 0
    z: list[float] = []
    for _ in range(runs):
        sessions = []
        for sim in clean:
            case = Case(sim.session, ruler, "forearm_edge", sim)
            sessions.append(session_from_joint_log(joint_log(case, noisy(case, rng, noise_deg, False)),
                                                   ruler, name=sim.session))
        measured = reference + rng.normal(size=3) * 0.002
        result = calibrate(ruler.contacts, sessions,
                           [ReferencePoint("ref", "forearm_edge", measured, 0.002)],
                           CalibrationOptions(leave_one_out=False))
        checked += len(result.logs) + len(result.excluded)
        excluded += len(result.excluded)
        failed += sum(1 for item in result.logs if item.fit is not None and not item.fit.consistent)
        z += [item.fit.statistic for item in (*result.logs, *result.excluded) if item.fit]
    return {"runs": runs, "logs_checked": checked, "excluded": excluded, "failed_in_fit": failed,
            "z_mean": float(np.mean(z)), "z_std": float(np.std(z, ddof=1)), "z_max": float(np.max(z))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=1200)
    parser.add_argument("--runs", type=int, default=200, help="false-alarm runs per case")
    parser.add_argument("--detect-runs", type=int, default=40, help="runs per error size")
    parser.add_argument("--noise-deg", type=float, default=0.02)
    parser.add_argument("--long", type=int, default=20000,
                        help="samples of the long-log false-alarm runs (0: none)")
    parser.add_argument("--calibrate-runs", type=int, default=0,
                        help="seeded calibrations of the five sample sessions (0: none)")
    parser.add_argument("--seed", type=int, default=12)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    started = time.perf_counter()
    report: dict[str, Any] = {"noise_deg": args.noise_deg, "samples": args.samples, "cases": []}
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases(args.samples, Path(tmp)) if args.runs else []:
            entry = {
                "case": case.name,
                "white": false_alarms(case, args.runs, args.noise_deg, False, args.seed),
                "ramp": false_alarms(case, args.runs, args.noise_deg, True, args.seed + 1),
                "stated": false_alarms(case, args.runs, args.noise_deg, False, args.seed + 4,
                                       stated=args.noise_deg),
                "detection": detection(case, args.detect_runs, args.noise_deg, args.seed + 2),
            }
            report["cases"].append(entry)
            if not args.json:
                _print_case(entry)
        if args.long and args.runs:
            for case in cases(args.long, Path(tmp))[::2]:
                entry = {"case": f"{case.name}, {args.long} samples",
                         "white": false_alarms(case, args.runs, args.noise_deg, False, args.seed)}
                report["cases"].append(entry)
                if not args.json:
                    _print_case(entry)
    for noise in sorted({args.noise_deg, 0.15}) if args.calibrate_runs else ():
        found = calibrate_false_alarms(args.calibrate_runs, args.samples, noise, args.seed + 3)
        report[f"calibrate_{noise:g}_deg"] = found
        if not args.json:
            print(f"calibrate, five sample sessions at {noise:g} deg: {found['excluded']} of "
                  f"{found['logs_checked']} logs left out, {found['failed_in_fit']} failing in the "
                  f"fit, z mean {found['z_mean']:+.2f} std {found['z_std']:.2f} max "
                  f"{found['z_max']:.2f} ({found['runs']} runs)")
    report["seconds"] = time.perf_counter() - started
    if args.json:
        json.dump(report, sys.stdout, indent=2)
        print()
    else:
        print(f"{report['seconds']:.0f} s")
    return 0


def _print_case(entry: dict[str, Any]) -> None:
    print(entry["case"])
    for label in ("white", "ramp", "stated"):
        if label in entry:
            f = entry[label]
            print(f"  false alarms ({label} noise): {f['false_alarms']} of {f['runs']} "
                  f"({100 * f['rate']:.1f} %), z mean {f['z_mean']:+.2f} std {f['z_std']:.2f} "
                  f"max {f['z_max']:.2f}, {f['pairs']} pairs")
    for row in entry.get("detection", []):
        curve = "  ".join(f"{s:g} mm {100 * r:.0f}%" for s, r in row["rates"].items())
        print(f"  detection, error {row['error']} (noise-free residual rms "
              f"{100 * row['residual_share']:.1f} % of the error): {curve}")
    sys.stdout.flush()


if __name__ == "__main__":
    raise SystemExit(main())
