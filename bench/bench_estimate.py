"""End-to-end estimate speed: lcest against a naive per-message pipeline, in the same run.

Generates (once, cached under ``bench/out/``) a simulated PUMA 560 forearm-edge session of N
samples (default 1 000 000, `lcest.simulate` with the bundled sample geometry) written as a ROS 2
bag with mcap storage.  Then times, each in a fresh interpreter:

(a) baseline: rosbags ``AnyReader`` + ``deserialize`` per message, one pinocchio
    ``framesForwardKinematics`` call per sample, and per-sample numpy accumulation of the
    edge-point normal equations (S += I - u u^T, b += (I - u u^T) a), then p = S^-1 b;
(b) ``lcest.estimate_log`` (bulk decode, batch link poses, running sums, sandwich covariance);
(c) ``lcest.read_log`` alone, to show how much of the estimate is reading.

Prints seconds, samples/s, the speed-up (a)/(b) and the ratio (b)/(c), and checks that both
pipelines find the same contact point (to 1e-9 m; lcest's before its errors-in-variables
correction, which the baseline does not make).  Targets (issue 4): (a)/(b) >= 5 and
(b)/(c) <= 1.5.

    python bench/bench_estimate.py                  # 1M samples
    python bench/bench_estimate.py --samples 100000
    python bench/bench_estimate.py --ratio-only --repeat 5   # estimate / read only, alternating
    python bench/bench_estimate.py --ratio-only --other-tree TREE  # also another version's lcest
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent

BASELINE = r"""
import json, sys, time
import numpy as np
import pinocchio as pin
from rosbags.highlevel import AnyReader
from lcest.geometry import load_geometry
path, geometry_path = sys.argv[1], sys.argv[2]
start = time.perf_counter()
geometry = load_geometry(geometry_path)
robot = geometry.robot
model = robot.model
data = model.createData()
frame = model.getFrameId("link3")
spec = geometry.contacts[0]
point, direction = spec.shape.point, spec.shape.direction
S = np.zeros((3, 3)); b = np.zeros(3); count = 0
order = None
with AnyReader([__import__("pathlib").Path(path)]) as reader:
    for connection, _, raw in reader.messages():
        msg = reader.deserialize(raw, connection.msgtype)
        if order is None:
            order = [list(msg.name).index(j) for j in robot.joint_names]
        q = np.asarray(msg.position)[order]
        pin.framesForwardKinematics(model, data, q)
        placement = data.oMf[frame]
        a = placement.rotation @ point + placement.translation
        u = placement.rotation @ direction
        projector = np.eye(3) - np.outer(u, u)
        S += projector
        b += projector @ a
        count += 1
position = np.linalg.solve(S, b)
print(json.dumps({"seconds": time.perf_counter() - start, "samples": count,
                  "position": position.tolist()}))
"""

LCEST = r"""
import json, sys, time
start = time.perf_counter()
import lcest
result = lcest.estimate_log(sys.argv[1], lcest.load_geometry(sys.argv[2]))
contact = result.contacts[0]
# the baseline has no errors-in-variables correction: compare the point before it
raw = contact.position + (contact.bias if contact.bias_corrected else 0.0)
print(json.dumps({"seconds": time.perf_counter() - start, "samples": result.samples_used,
                  "position": raw.tolist(), "bias": None if contact.bias is None else
                  contact.bias.tolist(), "module": lcest.__file__}))
"""

READ = r"""
import json, sys, time
start = time.perf_counter()
import lcest
joint_log = lcest.read_log(sys.argv[1])
print(json.dumps({"seconds": time.perf_counter() - start, "samples": len(joint_log)}))
"""


def _generate(out: Path, samples: int) -> tuple[Path, Path]:
    from lcest.formats.writers import write_log

    from lcest.demo import samples_dir
    from lcest.geometry import load_geometry
    from lcest.simulate import SimulationOptions, load_truth, simulate

    geometry_path = samples_dir() / "puma_true.yaml"
    path = out / f"puma_edge_{samples}_ros2_mcap"
    if not path.exists():
        out.mkdir(parents=True, exist_ok=True)
        print(f"simulating {samples} samples into {path} ...", file=sys.stderr, flush=True)
        geometry = load_geometry(geometry_path)
        truth = load_truth(samples_dir() / "puma_truth.yaml")
        sim = simulate(geometry, truth, SimulationOptions(samples=samples, noise_deg=0.02, seed=4),
                       session="ref")
        write_log(path, sim.stamps_ns, sim.joint_names, sim.position, format="ros2",
                  ros2_storage="mcap")
    return path, geometry_path


def _run(script: str, *args: str, tree: Path | None = None) -> dict[str, float]:
    """Run one measurement in a fresh interpreter; add its CPU seconds (user + system).

    CPU time is reported beside wall time because the benchmark machines are shared: it does
    not count waiting for a core.
    """
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    # One BLAS thread, as the lcest CLI sets it: the matrices are small and extra threads only
    # contend for the cores of a shared machine.  Same setting for the baseline.
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
    if tree is not None:  # another checkout's lcest, imported before the installed one
        env["PYTHONPATH"] = os.pathsep.join([str(tree), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    # Outside the checkout, so ``-c``'s current-folder entry of sys.path imports nothing.
    done = subprocess.run([sys.executable, "-c", script, *args], capture_output=True, text=True,
                          check=False, env=env, cwd=tempfile.gettempdir())
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if done.returncode != 0:
        raise SystemExit(f"benchmark child failed:\n{done.stderr}")
    result = json.loads(done.stdout.strip().splitlines()[-1])
    result["cpu"] = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return result


def _median(values: list[float]) -> float:
    ordered = sorted(values)
    mid = len(ordered) // 2
    return ordered[mid] if len(ordered) % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])


def _ratios(path: Path, geometry_path: Path, repeat: int, other: Path | None,
            differ_ok: bool = False) -> None:
    """Alternate read / estimate_log (/ ``other``'s estimate_log) ``repeat`` times; print the
    ratios.

    On a shared machine consecutive runs differ by more than the effect measured, so each
    estimate is divided by the read measured right before it, and the medians are printed.
    ``other``: a folder holding another version's importable ``lcest`` package (say, main's),
    measured in the same alternation; both must find the same point, bit for bit, unless
    ``differ_ok`` (a version that changes the numbers on purpose): then the gap is printed.
    """
    rows = []
    for run in range(repeat):
        read = _run(READ, str(path))
        ours = _run(LCEST, str(path), str(geometry_path))
        theirs = _run(LCEST, str(path), str(geometry_path), tree=other) if other else None
        line = (f"run {run + 1}: read {read['seconds']:.2f} s wall / {read['cpu']:.2f} s CPU; "
                f"estimate_log {ours['seconds']:.2f} / {ours['cpu']:.2f} "
                f"({ours['seconds'] / read['seconds']:.2f}x wall, "
                f"{ours['cpu'] / read['cpu']:.2f}x CPU)")
        if theirs is not None:
            if not str(theirs["module"]).startswith(str(other)):
                raise SystemExit(f"--other-tree: lcest came from {theirs['module']}, not {other}")
            gap = max(abs(a - b) for a, b in zip(ours["position"], theirs["position"]))
            if differ_ok and gap:
                line += f"; points {gap:.1e} m apart"
            elif gap:
                raise SystemExit(f"the two versions differ: {ours['position']} != "
                                 f"{theirs['position']}")
            line += (f"; {other}: {theirs['seconds']:.2f} / {theirs['cpu']:.2f} "
                     f"({theirs['seconds'] / read['seconds']:.2f}x wall, "
                     f"{theirs['cpu'] / read['cpu']:.2f}x CPU)")
        rows.append((read, ours, theirs))
        print(line, flush=True)
    ours_wall = _median([o["seconds"] / r["seconds"] for r, o, _ in rows])
    ours_cpu = _median([o["cpu"] / r["cpu"] for r, o, _ in rows])
    summary = (f"median estimate / read over {repeat} runs: estimate_log {ours_wall:.2f}x wall, "
               f"{ours_cpu:.2f}x CPU")
    if other is not None:
        theirs_wall = _median([t["seconds"] / r["seconds"] for r, _, t in rows if t])
        theirs_cpu = _median([t["cpu"] / r["cpu"] for r, _, t in rows if t])
        summary += f"; {other}: {theirs_wall:.2f}x wall, {theirs_cpu:.2f}x CPU"
    print(summary + " (target <= 1.2 wall)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=2, help="best of N runs for lcest and read")
    parser.add_argument("--out", type=Path, default=HERE / "out")
    parser.add_argument("--ratio-only", action="store_true",
                        help="skip the baseline; alternate read and estimate_log --repeat times "
                        "and print each run's estimate / read ratio")
    parser.add_argument("--other-tree", type=Path, default=None,
                        help="with --ratio-only: also time estimate_log from the lcest package in "
                        "this folder (another version, e.g. main's), in the same alternation")
    parser.add_argument("--differ-ok", action="store_true",
                        help="with --other-tree: the versions may find different points (print "
                        "the gap instead of failing)")
    args = parser.parse_args()
    path, geometry_path = _generate(args.out, args.samples)
    if args.ratio_only:
        _ratios(path, geometry_path, args.repeat, args.other_tree, args.differ_ok)
        return
    baseline = _run(BASELINE, str(path), str(geometry_path))
    ours = min((_run(LCEST, str(path), str(geometry_path)) for _ in range(args.repeat)),
               key=lambda r: r["seconds"])
    read = min((_run(READ, str(path)) for _ in range(args.repeat)), key=lambda r: r["seconds"])
    gap = max(abs(a - b) for a, b in zip(baseline["position"], ours["position"]))
    n = ours["samples"]
    print(f"machine: {platform.machine()} {platform.processor() or ''}, python "
          f"{platform.python_version()}; {n} samples, ROS 2 bag (mcap storage)")
    print(f"baseline (AnyReader + deserialize + per-sample pinocchio + numpy): "
          f"{baseline['seconds']:.2f} s wall, {baseline['cpu']:.2f} s CPU, "
          f"{baseline['samples'] / baseline['seconds']:,.0f} samples/s")
    print(f"lcest estimate_log: {ours['seconds']:.2f} s wall, {ours['cpu']:.2f} s CPU, "
          f"{n / ours['seconds']:,.0f} samples/s")
    print(f"lcest read_log only: {read['seconds']:.2f} s wall, {read['cpu']:.2f} s CPU")
    print(f"speed-up vs baseline: {baseline['seconds'] / ours['seconds']:.1f}x wall, "
          f"{baseline['cpu'] / ours['cpu']:.1f}x CPU (target >= 5)")
    print(f"estimate / read: {ours['seconds'] / read['seconds']:.2f} wall, "
          f"{ours['cpu'] / read['cpu']:.2f} CPU (target <= 1.5; includes importing pinocchio "
          "and loading the robot, which reading does not need)")
    print(f"largest difference between the two contact points: {gap:.2e} m (lcest before its "
          "errors-in-variables correction, which the baseline lacks)")
    if ours.get("bias") is not None:
        print("lcest's errors-in-variables correction: "
              + ", ".join(f"{axis} {v * 1e6:+.2f} um" for axis, v in zip("xyz", ours["bias"])))
    if gap > 1e-9:
        raise SystemExit("the pipelines disagree on the contact point")


if __name__ == "__main__":
    main()
