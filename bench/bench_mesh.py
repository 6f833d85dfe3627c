"""Curved and mesh contacts: time per solve against the code before the pseudo-normal signs.

Cases (link poses touching a fixed world point with a patch of the shape's surface, 0.1 mm
position noise, seeded):

* mesh: the UR5 forearm collision STL (1050 triangles) and visual DAE (21 022 triangles) from
  example-robot-data; ``lcest`` now against the baseline revision (default: the commit before
  the mesh rework, which signed distances with a winding number over every triangle and polished
  all 18 bounding-box starts on every sample), each in a fresh interpreter from an exported copy
  of that revision's ``lcest/`` folder, on the same poses.  The baseline is timed on fewer samples
  (it took minutes per thousand); the ratio is at equal sample counts.
* sphere, capsule, box against a point, and the forearm edge closed form, per sample at 100 000
  samples: the curved shapes' time over the edge's (issue 13 target: within 3x).
* calibrating a mesh pose, 3 logs x 1000 samples (issue 13 target: under 10 s): the Cartesian
  stage with a wrist of ``tests/calib/test_mesh_box.py`` carries the tool shape, its ruler pose a
  few millimetres and 1-2 degrees off; its three seeded logs press three faces of a box, or three
  sides of the UR5 forearm collision STL (the tube, the elbow and the wrist housings).  Timed: the
  box as its primitive (the baseline of the same run), the same box as an STL, the forearm STL,
  each with leave-one-out off and on (`lcest calibrate`'s default), and the forearm also with the
  code of ``--calibrate-baseline`` (exported as above), all from the same CSV logs in fresh
  interpreters.  Errors are against the simulated truth, in units of the reported std.

    python bench/bench_mesh.py
    python bench/bench_mesh.py --baseline 65fe6b2 --samples 1000 --skip-calibrate
    python bench/bench_mesh.py --skip-estimate --calibrate-baseline c6bf2f5
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parent

# Runs in a fresh interpreter with ``sys.path[0]`` set to the lcest source under test.
CASE = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
import numpy as np
from scipy.spatial.transform import Rotation
from lcest.shapes import Box, Capsule, ContactSpec, Edge, Mesh, Sphere
from lcest.solve import solve_contact

kind, path, samples, repeats = sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5])
rng = np.random.default_rng(7)
truth = np.array([0.5, -0.2, 0.4])
if kind == "mesh":
    import coal
    bvh = coal.MeshLoader().load(path, np.ones(3))
    vertices = np.array(bvh.vertices())
    triangles = np.array([[int(t[k]) for k in range(3)] for t in map(bvh.tri_indices, range(bvh.num_tris))])
    centres = vertices[triangles].mean(axis=1)
    seed = centres[np.argmax(centres[:, 0])]
    patch = np.flatnonzero(np.linalg.norm(centres - seed, axis=1) < 0.03)
    corners = vertices[triangles[rng.choice(patch, samples)]]
    local = np.einsum("nk,nki->ni", rng.dirichlet(np.ones(3), samples), corners)
    shape = Mesh(path, np.ones(3))
elif kind == "sphere":
    shape = Sphere(np.array([0.0, 0.0, 0.3]), 0.05)
    d = rng.normal(size=(samples, 3)); d[:, 2] = np.abs(d[:, 2]) + 1.0
    local = shape.center + shape.radius * d / np.linalg.norm(d, axis=1)[:, None]
elif kind == "capsule":
    shape = Capsule(np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.4, 0.03)
    angle = rng.uniform(-0.6, 0.6, samples)
    local = np.column_stack([0.03 * np.cos(angle), 0.03 * np.sin(angle), rng.uniform(0.05, 0.35, samples)])
elif kind == "box":
    shape = Box(np.array([0.1, 0.2, 0.3]), np.eye(3), np.zeros(3))
    local = np.column_stack([np.full(samples, 0.05), rng.uniform(-0.08, 0.08, samples),
                             rng.uniform(-0.12, 0.12, samples)])
else:  # the forearm edge closed form
    shape = Edge(np.array([0.06, -0.045, 0.0]), np.array([0.0, 0.0, 1.0]))
    local = shape.point + rng.uniform(0.0, 0.4, samples)[:, None] * shape.direction
rotations = Rotation.from_rotvec(rng.normal(size=(samples, 3)) * 0.3).as_matrix()
translations = truth - np.einsum("nij,nj->ni", rotations, local) + rng.normal(size=(samples, 3)) * 1e-4
spec = ContactSpec("c", "link", shape, "point")
best = float("inf")
for _ in range(repeats):
    start = time.perf_counter()
    estimate = solve_contact(spec, rotations, translations)
    best = min(best, time.perf_counter() - start)
error = float(np.linalg.norm(estimate.position - truth))
print(json.dumps({"seconds": best, "error_mm": error * 1e3, "std_mm": (estimate.std * 1e3).tolist(),
                  "converged": bool(estimate.converged)}))
"""


# Calibrates the geometry argv[2] from the CSV logs argv[4:] in a fresh interpreter with the lcest
# source under test first on the path; argv[3] "loo" turns leave-one-out on.
CALIBRATE = r"""
import json, sys, time
sys.path.insert(0, sys.argv[1])
from lcest.calib.calibrate import CalibrationOptions, calibrate
from lcest.calib.sessions import session_from_joint_log
from lcest.formats import read_log
from lcest.geometry import load_geometry

geometry = load_geometry(sys.argv[2])
sessions = [session_from_joint_log(read_log(path), geometry, name=f"log{k}")
            for k, path in enumerate(sys.argv[4:])]
start = time.perf_counter()
result = calibrate(list(geometry.contacts), sessions, [],
                   CalibrationOptions(leave_one_out=sys.argv[3] == "loo"))
seconds = time.perf_counter() - start
free = [p for p in result.parameters if p.free]
print(json.dumps({"seconds": seconds, "converged": bool(result.converged),
                  "offset": {p.name: p.offset for p in free}, "std": {p.name: p.std for p in free},
                  "held": [p.name for p in free if p.held],
                  "rms_after_mm": [item.rms_after * 1e3 for item in result.logs]}))
"""

CALIBRATE_SAMPLES = 1000


def calibration_cases(folder: Path, forearm: Path) -> dict[str, tuple[Path, list[str]]]:
    """Per case, the ruler geometry file and the three simulated CSV logs (written in ``folder``):
    the scenarios of ``tests/calib/test_mesh_box.py`` and ``tests/calib/test_mesh_starts.py``."""
    sys.path.insert(0, str(REPO))
    from lcest.simulate import write_simulated
    from tests.calib import test_mesh_box as stage
    from tests.calib.test_mesh_starts import forearm_logs, write_forearm_geometry
    from tests.conftest import STAGE_URDF

    (folder / "stage.urdf").write_text(STAGE_URDF)
    stage.write_box_stl(folder / "box.stl", stage.HALF)
    stage.SAMPLES = CALIBRATE_SAMPLES
    cases: dict[str, tuple[Path, list[str]]] = {}
    for kind in ("box", "mesh"):
        stage.write_geometry(folder, f"{kind}_true.yaml", kind, stage.TRUE_XYZ, stage.TRUE_RPY)
        ruler = stage.write_geometry(folder, f"{kind}_ruler.yaml", kind, stage.RULER_XYZ,
                                     stage.RULER_RPY)
        logs = stage.simulated_logs(folder, kind, stage.THREE_FACES)
        cases[kind] = (ruler, [str(write_simulated(sim, folder / f"{kind}{k}.csv"))
                               for k, sim in enumerate(logs)])
    true = write_forearm_geometry(folder, "forearm_true.yaml", forearm, stage.TRUE_XYZ,
                                  stage.TRUE_RPY)
    ruler = write_forearm_geometry(folder, "forearm_ruler.yaml", forearm, stage.RULER_XYZ,
                                   stage.RULER_RPY)
    cases["forearm"] = (ruler, [str(write_simulated(sim, folder / f"forearm{k}.csv"))
                                for k, sim in enumerate(forearm_logs(true, CALIBRATE_SAMPLES))])
    return cases


def run_calibration(source: Path, geometry: Path, logs: list[str], leave_one_out: bool) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CALIBRATE, str(source), str(geometry),
         "loo" if leave_one_out else "fit", *logs],
        check=True, capture_output=True, text=True, env={"OPENBLAS_NUM_THREADS": "1", "PATH": ""},
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def worst_error(result: dict) -> float:
    """Largest |offset - truth| / std over the free, determined pose parameters."""
    sys.path.insert(0, str(REPO))
    from tests.calib.test_mesh_box import true_offsets

    truth = true_offsets()
    return max(abs(result["offset"][name] - truth[name]) / result["std"][name]
               for name in result["offset"] if name not in result["held"])


def export_package(revision: str, folder: Path) -> Path:
    """``revision``'s lcest package laid out as installed under ``folder``: ``lcest/`` with its
    ``calib/`` and ``formats/`` folders inside (what a calibration needs)."""
    export(revision, folder)
    for part in ("calib", "formats"):
        archive = subprocess.run(["git", "-C", str(REPO), "archive", revision, part],
                                 check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(folder / "lcest")], input=archive, check=True)
    return folder


def bench_calibration(baseline: str) -> None:
    forearm = robots() / "ur_description/meshes/ur5/collision/forearm.stl"
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        (folder / "logs").mkdir()
        (folder / "old").mkdir()
        cases = calibration_cases(folder / "logs", forearm)
        old = export_package(baseline, folder / "old")
        print(f"calibrating a pose, 3 logs x {CALIBRATE_SAMPLES} samples (best of 1, fresh "
              "interpreter each; errors in std of the determined parameters):")
        reference: dict[bool, float] = {}
        for label, case in (("box primitive", "box"), ("box STL, 12 triangles", "mesh"),
                            ("UR5 forearm STL, 1050 triangles", "forearm")):
            geometry, logs = cases[case]
            for leave_one_out in (False, True):
                result = run_calibration(REPO, geometry, logs, leave_one_out)
                reference.setdefault(leave_one_out, result["seconds"])
                print(f"  {label}, leave-one-out {'on ' if leave_one_out else 'off'}: "
                      f"{result['seconds']:.2f} s ({result['seconds'] / reference[leave_one_out]:.1f}x "
                      f"the box primitive), converged {result['converged']}, worst error "
                      f"{worst_error(result):.2f} std, held {result['held'] or 'none'}, rms after "
                      + ", ".join(f"{v:.3f}" for v in result["rms_after_mm"]) + " mm")
        geometry, logs = cases["forearm"]
        before = run_calibration(old, geometry, logs, False)
        now = run_calibration(REPO, geometry, logs, False)
        print(f"  UR5 forearm STL at {baseline}, leave-one-out off: {before['seconds']:.2f} s "
              f"(now {now['seconds']:.2f} s, {before['seconds'] / now['seconds']:.1f}x faster), "
              f"converged {before['converged']}, worst error {worst_error(before):.2f} std, rms after "
              + ", ".join(f"{v:.3f}" for v in before["rms_after_mm"]) + " mm")


def run_case(source: Path, kind: str, path: str, samples: int, repeats: int = 1) -> dict:
    out = subprocess.run(
        [sys.executable, "-c", CASE, str(source), kind, path, str(samples), str(repeats)],
        check=True, capture_output=True, text=True, env={"OPENBLAS_NUM_THREADS": "1", "PATH": ""},
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def export(revision: str, folder: Path) -> Path:
    """The ``lcest/`` folder of ``revision`` under ``folder`` (core modules only: all a solve needs)."""
    archive = subprocess.run(["git", "-C", str(REPO), "archive", revision, "lcest"],
                             check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", str(folder)], input=archive, check=True)
    return folder


def robots() -> Path:
    from importlib import metadata

    return Path(str(metadata.distribution("example-robot-data").locate_file(
        "cmeel.prefix/share/example-robot-data/robots")))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="65fe6b2", help="revision to compare against")
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--calibrate-baseline", default="c6bf2f5",
                        help="revision whose calibration of the forearm pose is timed beside")
    parser.add_argument("--skip-estimate", action="store_true", help="only the calibration part")
    parser.add_argument("--skip-calibrate", action="store_true", help="only the estimate parts")
    args = parser.parse_args()
    if not args.skip_estimate:
        bench_estimate(args.baseline, args.samples)
    if not args.skip_calibrate:
        bench_calibration(args.calibrate_baseline)


def bench_estimate(baseline: str, samples: int) -> None:
    meshes = robots() / "ur_description/meshes/ur5"
    cases = [("1k-triangle collision STL", str(meshes / "collision/forearm.stl"), 100),
             ("21k-triangle visual DAE", str(meshes / "visual/forearm.dae"), 11)]
    with tempfile.TemporaryDirectory() as tmp:
        old = export(baseline, Path(tmp))
        print(f"mesh against a point (baseline {baseline}, best of 1 run each):")
        for label, path, baseline_samples in cases:
            before = run_case(old, "mesh", path, baseline_samples)
            same = run_case(REPO, "mesh", path, baseline_samples)
            now = run_case(REPO, "mesh", path, samples)
            print(f"  {label}: {baseline_samples} samples {before['seconds']:.2f} s -> "
                  f"{same['seconds']:.3f} s ({before['seconds'] / same['seconds']:.0f}x); "
                  f"{samples} samples {now['seconds']:.2f} s, error {now['error_mm']:.3f} mm, "
                  f"std {max(now['std_mm']):.3f} mm, converged {now['converged']}")
    print("per sample at 100000 samples, against the edge closed form (best of 3; the edge is "
          "timed before and after the others, its best counts):")
    first = run_case(REPO, "edge", "", 100_000, 3)["seconds"]
    curved = {kind: run_case(REPO, kind, "", 100_000, 3) for kind in ("sphere", "capsule", "box")}
    edge = min(first, run_case(REPO, "edge", "", 100_000, 3)["seconds"])
    print(f"  edge: {edge:.3f} s (first run {first:.3f} s)")
    for kind, result in curved.items():
        print(f"  {kind}: {result['seconds']:.3f} s ({result['seconds'] / edge:.1f}x the edge), "
              f"error {result['error_mm'] * 1e3:.2f} um, std {max(result['std_mm']) * 1e3:.2f} um")


if __name__ == "__main__":
    main()
