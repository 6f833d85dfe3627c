"""Benchmark: calibrate's solver vs scipy's finite differences over the same residuals.

The paper's experiment (PUMA 560 link-3 edge, ruler geometry centimetres off), 3 logs x 1000
samples at 0.02 deg joint noise, simulated with `lcest.simulate`.  The same problem (same residual
function, start, weights, bounds and tolerances) is solved three ways:

- baseline: scipy ``least_squares`` (trf) over every unknown with ``jac="2-point"`` (scipy
  differentiates the residual function);
- the same joint solve with the analytic Jacobian;
- calibrate's solver: variable projection (calib.varpro) with the analytic Jacobians, trf over
  the nonlinear unknowns only.

and the optima are compared.  The whole calibrate (sigma passes, blinding, bias, covariance;
leave-one-out off) is timed with calibrate's solver and with the 2-point baseline, and with
calibrate's solver on the plain (not whitened, ``whiten=False``) residuals beside the default
whitened ones (calib.whitening), in the same run.

BLAS is pinned to one thread before numpy loads: the matrices here are small (~9000 x 13), where
threads only add overhead, and on a loaded machine they oversubscribe the cores (we measured a
40x slower SVD with the default thread count on a busy 2-core box).

Run: ``python bench/bench_calibrate.py [--repeat N]``
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import logging
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

GEOMETRY = """lcest: 1
robot: puma560
contacts:
  - name: forearm_edge
    link: link3
    shape: {{type: edge, point: {point}, direction: {direction}}}
    environment: point
    prior: {{point: 0.03, direction_deg: 5}}
"""
# Start configurations (joint1, joint2, joint3) and touch positions along the edge; further logs
# for the scaling runs cycle through joint-1 values.
CONFIGS = [(0.0, -0.5, 2.6), (0.4, -0.3, 2.9), (0.9, -0.4, 2.7)]
ALONG = [0.12, 0.33, 0.22]


def sessions(
    folder: Path, samples: int, count: int = 3, truths: list[object] | None = None
) -> tuple[list[object], object]:
    """``count`` simulated sessions and the ruler geometry; ``truths`` (if given) receives each
    session's true environment point (world, metres)."""
    from lcest.calib.sessions import session_from_joint_log

    from lcest.geometry import load_geometry
    from lcest.jointlog import JointLog, LogSource
    from lcest.simulate import SimulationOptions, simulate, truth_from_dict

    (folder / "true.yaml").write_text(
        GEOMETRY.format(point=[0.06, -0.045, 0.0], direction=[0, 0, 1])
    )
    (folder / "ruler.yaml").write_text(
        GEOMETRY.format(point=[0.085, -0.035, 0.02], direction=[0.0523, 0.02, 0.998])
    )
    true = load_geometry(folder / "true.yaml")
    ruler = load_geometry(folder / "ruler.yaml")
    out = []
    for k in range(count):
        j1, j2, j3 = CONFIGS[k % 3]
        j1 += 0.15 * (k // 3)
        truth = truth_from_dict({"lcest": 1, "sessions": [{
            "name": f"s{k}", "environment": {"touch": {"along": ALONG[k % 3]}},
            "motion": {"start": {"joint1": j1, "joint2": j2, "joint3": j3},
                       "sweep": {"joint2": [-0.3, 0.3]}, "solve": ["joint3"]},
        }]})
        sim = simulate(true, truth, SimulationOptions(samples=samples, noise_deg=0.02, seed=k))
        if truths is not None:
            truths.append(np.asarray(sim.environment.point, dtype=np.float64))
        joint_log = JointLog(sim.stamps_ns, sim.joint_names, sim.position, None, None,
                             LogSource(path=f"s{k}", format="csv"))
        out.append(session_from_joint_log(joint_log, ruler, name=f"s{k}"))
    return out, ruler


def _timed(call: object) -> float:
    start = time.perf_counter()
    call()  # type: ignore[operator]
    return time.perf_counter() - start


def core_solve(
    logs: list[Any], ruler: Any, repeat: int, references: list[Any] | None = None
) -> dict[str, tuple[float, Any]]:
    """The joint MAP solve alone (same problem, same start) by each of MODES."""
    import numpy as np
    from lcest.calib.calibrate import CalibrationOptions, _run, build_shapes
    from lcest.calib.problem import CalibrationProblem
    from lcest.calib.residuals import BlockPoses
    from lcest.calib.start import nominal_environment

    contacts = ruler.contacts
    shapes = build_shapes(contacts, None, None)
    envs = {
        (0, j): nominal_environment(
            shapes[0], "point", BlockPoses.from_poses(*s.poses["forearm_edge"]), log=s.log
        )
        for j, s in enumerate(logs)
    }
    problem = CalibrationProblem(shapes, logs, envs, [2e-4], references or [])  # type: ignore[arg-type]
    columns = np.arange(problem.size)
    theta = np.zeros(problem.size)
    jac_time = min(_timed(lambda: problem.jacobian(theta, columns)) for _ in range(repeat * 5))
    res_time = min(_timed(lambda: problem.residuals(theta)) for _ in range(repeat * 5))
    print(f"  {len(logs):3d} logs: one analytic Jacobian {jac_time * 1000:.2f} ms; one residual "
          f"{res_time * 1000:.3f} ms, so a 2-point Jacobian ({problem.size} + 1 residuals) "
          f"{(problem.size + 1) * res_time * 1000:.2f} ms: "
          f"{(problem.size + 1) * res_time / jac_time:.1f}x")
    out = {}
    for mode, (jacobian, solver) in MODES.items():
        options = CalibrationOptions(jacobian=jacobian, solver=solver)  # type: ignore[arg-type]
        best = float("inf")
        for _ in range(repeat):
            start = time.perf_counter()
            fit = _run(problem, np.zeros(problem.size), columns, options)
            best = min(best, time.perf_counter() - start)
        out[mode] = (best, fit)
    return out


#: The solves compared: calibrate's own, the joint analytic one, and the 2-point baseline.
MODES = {
    "calibrate": ("analytic", "separable"),
    "joint analytic": ("analytic", "joint"),
    "joint 2-point": ("2-point", "joint"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--logs", type=int, nargs="+", default=[3, 10, 30])
    parser.add_argument("--whole", type=int, nargs="*", default=[],
                        help="also time the whole calibrate at these log counts")
    parser.add_argument("--leave-one-out", action="store_true",
                        help="with --whole: include the leave-one-out check")
    parser.add_argument("--reference", action="store_true",
                        help="the paper's setting: one more log whose contact point is known "
                        "(1 mm std) as a reference")
    args = parser.parse_args()
    logging.disable(logging.WARNING)
    from lcest.calib.calibrate import CalibrationOptions, calibrate

    print("joint MAP solve (same problem and start), best of", args.repeat)
    for count in args.logs:
        truths: list[Any] = []
        with tempfile.TemporaryDirectory() as tmp:
            logs, ruler = sessions(Path(tmp), args.samples, count + args.reference, truths)
        references = []
        if args.reference:
            from lcest.calib.problem import ReferencePoint

            references = [ReferencePoint(logs[-1].log, "forearm_edge", truths[-1], 1e-3)]
        runs = core_solve(logs, ruler, args.repeat, references)
        (tb, fb) = runs["joint 2-point"]
        for mode in ("calibrate", "joint analytic"):
            t, f = runs[mode]
            scale = np.maximum(np.abs(fb.theta), 1e-3)  # relative, floored at 1 mm / 1 mrad
            name = f"{count}{'+1 ref.' if args.reference else ''} logs x {args.samples}"
            print(f"  {name}: {mode:>14} {t * 1000:8.1f} ms "
                  f"({f.nfev:2d} evaluations) vs 2-point {tb * 1000:8.1f} ms ({fb.nfev}): "
                  f"{tb / t:5.1f}x; optimum differs by "
                  f"{np.max(np.abs(f.theta - fb.theta) / scale):.1e} relative")
    print("whole calibrate (start, MAP, identifiability, blinded re-solve, covariance), "
          f"3 logs x {args.samples}, no leave-one-out")
    with tempfile.TemporaryDirectory() as tmp:
        logs, ruler = sessions(Path(tmp), args.samples)
    results = {}
    for mode in ("calibrate", "calibrate, plain", "joint 2-point"):
        jacobian, solver = MODES[mode.split(",")[0]]
        options = CalibrationOptions(leave_one_out=False, jacobian=jacobian,  # type: ignore[arg-type]
                                     solver=solver, whiten=not mode.endswith("plain"))  # type: ignore[arg-type]
        times = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            result = calibrate(ruler.contacts, logs, [], options)  # type: ignore[arg-type, attr-defined]
            times.append(time.perf_counter() - start)
        results[mode] = result
        print(f"  {mode:>16}: best {min(times) * 1000:8.1f} ms  median "
              f"{statistics.median(times) * 1000:8.1f} ms  converged {result.converged}")
    a = np.concatenate([[p.offset for p in results["calibrate"].parameters]]
                       + [log.after for log in results["calibrate"].logs])
    n = np.concatenate([[p.offset for p in results["joint 2-point"].parameters]]
                       + [log.after for log in results["joint 2-point"].logs])
    scale = np.maximum(np.abs(a), 1e-3)
    print(f"  calibrated geometry and points differ by {np.max(np.abs(a - n) / scale):.1e} relative")
    for count in args.whole:
        whole_at(count, args.samples, args.leave_one_out)


def whole_at(count: int, samples: int, leave_one_out: bool) -> None:
    """The whole calibrate on ``count`` logs, once each: calibrate's solver against the joint
    trf with the analytic Jacobian in every solve (2-point there takes minutes at 30 logs)."""
    from lcest.calib.calibrate import CalibrationOptions, calibrate

    with tempfile.TemporaryDirectory() as tmp:
        logs, ruler = sessions(Path(tmp), samples, count)
    line = []
    for solver, whiten in (("separable", True), ("joint", True), ("separable", False)):
        options = CalibrationOptions(leave_one_out=leave_one_out, solver=solver,  # type: ignore[arg-type]
                                     whiten=whiten)
        start = time.perf_counter()
        calibrate(ruler.contacts, logs, [], options)  # type: ignore[arg-type, attr-defined]
        line.append(time.perf_counter() - start)
    print(f"  whole calibrate, {count} logs x {samples}{', leave-one-out' if leave_one_out else ''}:"
          f" calibrate's solver {line[0]:.2f} s, joint analytic {line[1]:.2f} s:"
          f" {line[1] / line[0]:.1f}x; not whitened {line[2]:.2f} s")


if __name__ == "__main__":
    main()
