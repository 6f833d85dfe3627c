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

    python bench/bench_mesh.py
    python bench/bench_mesh.py --baseline 65fe6b2 --samples 1000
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
    args = parser.parse_args()
    meshes = robots() / "ur_description/meshes/ur5"
    cases = [("1k-triangle collision STL", str(meshes / "collision/forearm.stl"), 100),
             ("21k-triangle visual DAE", str(meshes / "visual/forearm.dae"), 11)]
    with tempfile.TemporaryDirectory() as tmp:
        old = export(args.baseline, Path(tmp))
        print(f"mesh against a point (baseline {args.baseline}, best of 1 run each):")
        for label, path, baseline_samples in cases:
            before = run_case(old, "mesh", path, baseline_samples)
            same = run_case(REPO, "mesh", path, baseline_samples)
            now = run_case(REPO, "mesh", path, args.samples)
            print(f"  {label}: {baseline_samples} samples {before['seconds']:.2f} s -> "
                  f"{same['seconds']:.3f} s ({before['seconds'] / same['seconds']:.0f}x); "
                  f"{args.samples} samples {now['seconds']:.2f} s, error {now['error_mm']:.3f} mm, "
                  f"std {max(now['std_mm']):.3f} mm, converged {now['converged']}")
    print("per sample at 100000 samples, against the edge closed form (best of 3):")
    edge = run_case(REPO, "edge", "", 100_000, 3)["seconds"]
    print(f"  edge: {edge:.3f} s")
    for kind in ("sphere", "capsule", "box"):
        seconds = run_case(REPO, kind, "", 100_000, 3)["seconds"]
        print(f"  {kind}: {seconds:.3f} s ({seconds / edge:.1f}x the edge)")


if __name__ == "__main__":
    main()
